//! What answers say of a recorded image path: never where the server keeps its files.

use std::path::{Component, Path};

/// `path` as answers show it. A relative path stays as recorded, less any `.` and the
/// part up to its last `..` (`../shared/data/x.jpg` → `shared/data/x.jpg`); an absolute
/// one is cut to its folder and file name (`/srv/city/database/x.jpg` → `database/x.jpg`).
/// So no answer carries an absolute path of the server's filesystem, and the row `id`
/// stays the key to the image (`GET /v1/images/{id}`).
pub fn public_path(path: &Path) -> String {
    let mut absolute = false;
    let mut parts = Vec::new();
    for c in path.components() {
        match c {
            Component::Prefix(_) | Component::RootDir => absolute = true,
            Component::ParentDir => parts.clear(),
            Component::CurDir => {}
            Component::Normal(s) => parts.push(s.to_string_lossy()),
        }
    }
    let keep = if absolute { 2 } else { parts.len() };
    parts[parts.len().saturating_sub(keep)..].join("/")
}

/// The file name of `path`, for answers that name a file the server wrote.
pub fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_answered_path_is_absolute_or_climbs() {
        let p = |s: &str| public_path(Path::new(s));
        assert_eq!(
            p("/srv/city/images/test/database/@1@2@.jpg"),
            "database/@1@2@.jpg"
        );
        assert_eq!(p("/x.jpg"), "x.jpg");
        assert_eq!(p("data/city/db/a.jpg"), "data/city/db/a.jpg");
        assert_eq!(p("./a/../../shared/data/b.png"), "shared/data/b.png");
        assert_eq!(p("uploaded/7.jpg"), "uploaded/7.jpg");
        assert_eq!(
            file_name(Path::new("/var/lib/vgloc/city.vgdb")),
            "city.vgdb"
        );
    }
}
