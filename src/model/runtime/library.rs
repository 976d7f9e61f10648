//! Finding, checking and opening the onnxruntime shared library, and installing it.
//!
//! Looked for in `VGLOC_ORT_LIB`, then `ORT_DYLIB_PATH`, then where `vgloc runtime install
//! onnxruntime` puts it (`$VGLOC_CACHE/onnxruntime/`, the cache the model weights use).
//! Before the library is opened its ELF header is checked against this machine, so that a
//! wrong file gets an error naming it and the fix instead of a loader message; the `ort`
//! crate then checks its version (at least [`MIN_MINOR`]).

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, OnceLock};

/// The lowest onnxruntime 1.x the runtime accepts: that of the `api-17` feature.
pub const MIN_MINOR: u32 = ort::MINOR_VERSION;

/// The onnxruntime wheel `vgloc runtime install onnxruntime` fetches unless told otherwise
/// (the version the benchmarks and tests ran with).
pub const DEFAULT_VERSION: &str = "1.32.0";

/// The file name of the installed library in the cache folder.
pub const INSTALLED_NAME: &str = "libonnxruntime.so";

/// How to get the library, for messages.
pub const INSTALL_HINT: &str =
    "run `vgloc runtime install onnxruntime`, or set VGLOC_ORT_LIB to a libonnxruntime.so (onnxruntime ≥ 1.17)";

named_enum! {
    /// What `vgloc runtime install` fetches (tract is built in).
    Installable("installable runtime") {
        /// The onnxruntime library, from the PyPI wheel.
        Onnxruntime = "onnxruntime",
    }
}

/// An opened onnxruntime library and its environment (one per process).
pub struct OrtLibrary {
    /// The file that was opened.
    pub path: PathBuf,
    /// Its version, e.g. `1.32.0`.
    pub version: String,
    pub(crate) env: ort::environment::Environment,
}

/// Why no library could be opened.
#[derive(Debug, thiserror::Error)]
pub enum LibraryError {
    /// None was named and none is installed.
    #[error("no onnxruntime library found ({tried}); {INSTALL_HINT}")]
    NotFound {
        /// Where it was looked for.
        tried: String,
    },
    /// One was found but cannot be used.
    #[error("{0}")]
    Unusable(String),
}

/// Where the library comes from, and the variable that named it.
fn locate() -> Result<(PathBuf, &'static str), LibraryError> {
    for var in ["VGLOC_ORT_LIB", "ORT_DYLIB_PATH"] {
        if let Some(v) = std::env::var_os(var).filter(|v| !v.is_empty()) {
            return Ok((PathBuf::from(v), var));
        }
    }
    let dir = install_dir().map_err(|e| LibraryError::NotFound {
        tried: format!("VGLOC_ORT_LIB and ORT_DYLIB_PATH unset, {e}"),
    })?;
    let installed = dir.join(INSTALLED_NAME);
    if installed.is_file() {
        return Ok((installed, "the vgloc cache"));
    }
    Err(LibraryError::NotFound {
        tried: format!(
            "VGLOC_ORT_LIB and ORT_DYLIB_PATH unset, no {}",
            installed.display()
        ),
    })
}

/// `$VGLOC_CACHE/onnxruntime` (else `~/.cache/vgloc/onnxruntime`).
pub fn install_dir() -> Result<PathBuf> {
    Ok(crate::model::zoo::cache_dir()?.join("onnxruntime"))
}

static OPENED: OnceLock<OrtLibrary> = OnceLock::new();
static OPENING: Mutex<()> = Mutex::new(());

/// Opens the library once per process; later calls return it, and refuse a different
/// file than the one already open (a process can hold only one onnxruntime).
pub fn open() -> Result<&'static OrtLibrary, LibraryError> {
    let (path, from) = locate()?;
    let _one_at_a_time = OPENING.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(lib) = OPENED.get() {
        if same_file(&lib.path, &path) {
            return Ok(lib);
        }
        return Err(LibraryError::Unusable(format!(
            "onnxruntime is already loaded from {} in this process; {} (from {from}) needs a new process",
            lib.path.display(),
            path.display()
        )));
    }
    let lib = open_file(&path, from).map_err(|e| LibraryError::Unusable(format!("{e:#}")))?;
    Ok(OPENED.get_or_init(|| lib))
}

fn same_file(a: &Path, b: &Path) -> bool {
    a == b || matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
}

/// Checks and opens `path` (named by `from`).
fn open_file(path: &Path, from: &str) -> Result<OrtLibrary> {
    let shown = path.display();
    if !path.exists() {
        bail!("onnxruntime library {shown} (from {from}) does not exist; {INSTALL_HINT}");
    }
    if !path.is_file() {
        bail!("onnxruntime library {shown} (from {from}) is not a file; {INSTALL_HINT}");
    }
    let path = path
        .canonicalize()
        .with_context(|| format!("resolving {shown}"))?;
    check_elf(&path)?;
    let builder = ort::init_from(&path).map_err(|e| match e {
        ort::LoadDynamicError::BadVersion { version_str, .. } => anyhow::anyhow!(
            "onnxruntime library {shown} is version {version_str}; vgloc needs onnxruntime ≥ 1.{MIN_MINOR}: {INSTALL_HINT}"
        ),
        ort::LoadDynamicError::MissingApi { .. } => anyhow::anyhow!(
            "{shown} is a shared library but not onnxruntime (no OrtGetApiBase symbol); {INSTALL_HINT}"
        ),
        other => anyhow::anyhow!("cannot open onnxruntime library {shown}: {other}; {INSTALL_HINT}"),
    })?;
    let version = version_string(&path).unwrap_or_else(|| "?".into());
    let env = builder
        .with_name("vgloc")
        .build()
        .map_err(|e| anyhow::anyhow!("onnxruntime {shown}: creating its environment: {e}"))?;
    Ok(OrtLibrary { path, version, env })
}

/// The version the library reports (`OrtGetApiBase()->GetVersionString()`); opening it
/// again returns the handle `ort` already holds.
fn version_string(path: &Path) -> Option<String> {
    // SAFETY: `ort` has just loaded this file and initialised it, so opening it again runs
    // no initialiser: the loader hands back the handle it holds.
    let lib = unsafe { libloading::Library::new(path) }.ok()?;
    // SAFETY: `ort` checked that the library exports OrtGetApiBase, declared in
    // onnxruntime_c_api.h as `const OrtApiBase* ORT_API_CALL OrtGetApiBase(void)`: the
    // type named here (ORT_API_CALL is the system ABI).
    let get: libloading::Symbol<unsafe extern "system" fn() -> *const ort::sys::OrtApiBase> =
        unsafe { lib.get(b"OrtGetApiBase") }.ok()?;
    // SAFETY: it takes nothing and returns a pointer to the library's static OrtApiBase.
    let base = unsafe { get() };
    if base.is_null() {
        return None;
    }
    // SAFETY: `base` is non-null and points to that static struct, whose GetVersionString
    // takes nothing and returns a static NUL-terminated string.
    let v = unsafe { ((*base).GetVersionString)() };
    if v.is_null() {
        return None;
    }
    // SAFETY: `v` is that string, non-null, kept loaded by `lib` while it is copied here.
    let text = unsafe { std::ffi::CStr::from_ptr(v) };
    Some(text.to_string_lossy().into_owned())
}

/// The ELF machine number of this build's architecture (`None`: not checked here).
fn host_machine() -> Option<(u16, &'static str)> {
    match std::env::consts::ARCH {
        "x86_64" => Some((62, "x86_64")),
        "aarch64" => Some((183, "aarch64")),
        _ => None,
    }
}

fn machine_name(m: u16) -> String {
    match m {
        3 => "x86 (32-bit)".into(),
        40 => "arm (32-bit)".into(),
        62 => "x86_64".into(),
        183 => "aarch64".into(),
        243 => "riscv".into(),
        other => format!("ELF machine {other}"),
    }
}

/// Refuses a file that is not a 64-bit little-endian ELF library for this machine.
fn check_elf(path: &Path) -> Result<()> {
    if !cfg!(target_os = "linux") {
        return Ok(());
    }
    let shown = path.display();
    let mut head = [0u8; 20];
    let n = {
        use std::io::Read;
        let mut f = std::fs::File::open(path).with_context(|| format!("opening {shown}"))?;
        f.read(&mut head)
            .with_context(|| format!("reading {shown}"))?
    };
    if n < head.len() || &head[..4] != b"\x7fELF" {
        bail!("{shown} is not a shared library (no ELF header); {INSTALL_HINT}");
    }
    let machine = u16::from_le_bytes([head[18], head[19]]);
    if let Some((host, name)) = host_machine() {
        if head[4] != 2 || head[5] != 1 || machine != host {
            let built = if head[4] != 2 {
                format!("{} (32-bit)", machine_name(machine))
            } else {
                machine_name(machine)
            };
            bail!(
                "{shown} is built for {built}, but this machine is {name}: run `vgloc runtime install onnxruntime` on this machine, or set VGLOC_ORT_LIB to an {name} libonnxruntime.so"
            );
        }
    }
    Ok(())
}

/// Says once per process that `auto` runs tract, and why.
pub fn note_fallback(e: &LibraryError) {
    static SAID: std::sync::Once = std::sync::Once::new();
    SAID.call_once(|| match e {
        LibraryError::NotFound { .. } => tracing::info!(
            "runtime auto: using tract, onnxruntime's library is not installed; for 3-10x faster extraction {INSTALL_HINT}"
        ),
        LibraryError::Unusable(why) => {
            tracing::warn!("runtime auto: using tract, onnxruntime cannot be used: {why}")
        }
    });
}

/// Fetches the `onnxruntime` wheel (`version`, else [`DEFAULT_VERSION`]) with
/// `python -m pip download --no-deps` into the cache, extracts its shared library to
/// `install_dir()/libonnxruntime.so`, checks that it opens, and returns its path.
pub fn install(python: &Path, version: Option<&str>) -> Result<PathBuf> {
    let dir = install_dir()?;
    let wheels = dir.join("wheels");
    std::fs::create_dir_all(&wheels).with_context(|| format!("creating {}", wheels.display()))?;
    let version = version.unwrap_or(DEFAULT_VERSION);
    let spec = format!("onnxruntime=={version}");
    eprintln!("fetching {spec} with {} -m pip download", python.display());
    let status = Command::new(python)
        .args([
            "-m",
            "pip",
            "download",
            "--no-deps",
            "--disable-pip-version-check",
        ])
        .args(["--only-binary", ":all:", "-d"])
        .arg(&wheels)
        .arg(&spec)
        .stdout(Stdio::null())
        .status()
        .with_context(|| format!("running {} (pass --python PATH)", python.display()))?;
    if !status.success() {
        bail!(
            "pip could not download {spec} for this machine ({status}): check the version, or pass --python with a Python that has pip"
        );
    }
    let wheel = std::fs::read_dir(&wheels)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n.starts_with(&format!("onnxruntime-{version}-")) && n.ends_with(".whl")
            })
        })
        .max()
        .with_context(|| {
            format!(
                "pip reported success but no onnxruntime-{version}-*.whl is in {}",
                wheels.display()
            )
        })?;
    let target = dir.join(INSTALLED_NAME);
    let partial = dir.join(format!("{INSTALLED_NAME}.partial"));
    // A wheel is a zip file; Python (there for pip anyway) extracts the one member.
    let script = "import sys, zipfile, shutil\n\
        z = zipfile.ZipFile(sys.argv[1])\n\
        names = [n for n in z.namelist() if n.startswith('onnxruntime/capi/libonnxruntime.so')]\n\
        if not names: sys.exit('no onnxruntime/capi/libonnxruntime.so* in ' + sys.argv[1])\n\
        with z.open(max(names)) as src, open(sys.argv[2], 'wb') as dst: shutil.copyfileobj(src, dst)\n";
    let status = Command::new(python)
        .args(["-c", script])
        .arg(&wheel)
        .arg(&partial)
        .status()
        .with_context(|| format!("running {}", python.display()))?;
    if !status.success() {
        bail!("extracting the library from {} failed", wheel.display());
    }
    check_elf(&partial)?;
    std::fs::rename(&partial, &target)
        .with_context(|| format!("moving the library to {}", target.display()))?;
    Ok(target)
}
