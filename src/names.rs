//! Named enums: unit enums whose variants have one name each, shared by serde (config
//! files, sidecars, JSON answers), `FromStr` and the command line, so that no list of
//! names is kept by hand beside the enum.
//!
//! [`named_enum!`] defines such an enum; an enum whose serde names or parsing are its own
//! (aliases, other file names) gets its command-line names from `named_enum!(impl ...)`.
//! Either way the enum implements [`clap::ValueEnum`], so a flag is typed by it
//! (`#[arg(value_enum)]`); a flag that takes only some of the values uses [`subset`].

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use clap::ValueEnum;

/// Error for a name that is not one of a fixed set (CLI flags, config files).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} '{got}': expected one of {valid}")]
pub struct ParseNameError {
    what: &'static str,
    got: String,
    valid: String,
}

impl ParseNameError {
    /// `got` is not one of `names`, the names of a `what`.
    pub fn new(
        what: &'static str,
        got: &str,
        names: impl IntoIterator<Item = &'static str>,
    ) -> Self {
        ParseNameError {
            what,
            got: got.to_string(),
            valid: names.into_iter().collect::<Vec<_>>().join(", "),
        }
    }
}

/// Defines a unit enum with one name per variant: `ALL`, `as_str`, `Display`, `FromStr`
/// (its [`ParseNameError`] lists the names), serde under the same names, and
/// [`clap::ValueEnum`] (each variant's doc is its help in `--help`).
///
/// ```ignore
/// named_enum! {
///     /// Docs of the enum.
///     #[derive(Default)]
///     Colour("colour") {
///         /// Docs of the variant (its `--help` line).
///         #[default]
///         Red = "red",
///         Green = "green",
///     }
/// }
/// ```
///
/// `named_enum!(impl Name { Variant = "name", ... })` gives an enum defined by hand (its
/// serde and `FromStr` its own) the same `ALL`, `as_str` and `ValueEnum`.
macro_rules! named_enum {
    (@names $name:ident { $($var:ident = $s:literal,)+ }) => {
        impl $name {
            /// Every value, in declaration order.
            pub const ALL: &'static [$name] = &[$($name::$var,)+];
            /// Its name on the command line (and, unless the enum says otherwise, in files).
            pub fn as_str(self) -> &'static str {
                match self { $($name::$var => $s,)+ }
            }
        }
    };
    (impl $name:ident { $($var:ident = $s:literal,)+ }) => {
        named_enum!(@names $name { $($var = $s,)+ });

        impl ::clap::ValueEnum for $name {
            fn value_variants<'a>() -> &'a [Self] {
                Self::ALL
            }
            fn to_possible_value(&self) -> ::std::option::Option<::clap::builder::PossibleValue> {
                Some(::clap::builder::PossibleValue::new(self.as_str()))
            }
        }
    };
    ($(#[$meta:meta])* $name:ident ($what:literal) { $($(#[$vmeta:meta])* $var:ident = $s:literal,)+ }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, ::serde::Serialize, ::serde::Deserialize, ::clap::ValueEnum)]
        pub enum $name { $($(#[$vmeta])* #[serde(rename = $s)] #[value(name = $s)] $var,)+ }

        named_enum!(@names $name { $($var = $s,)+ });

        impl ::std::fmt::Display for $name {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl ::std::str::FromStr for $name {
            type Err = $crate::names::ParseNameError;
            fn from_str(s: &str) -> ::std::result::Result<Self, Self::Err> {
                Self::ALL.iter().copied().find(|v| v.as_str() == s).ok_or_else(|| {
                    $crate::names::ParseNameError::new(
                        $what,
                        s,
                        Self::ALL.iter().map(|v| v.as_str()),
                    )
                })
            }
        }
    };
}

/// A clap parser for the values of `T` that `keep` accepts (a flag that takes only some of
/// an enum's values); `--help` and the error for another value list those, as clap lists a
/// `value_enum`'s.
pub fn subset<T>(keep: fn(&T) -> bool) -> impl TypedValueParser<Value = T>
where
    T: ValueEnum + Clone + Send + Sync + 'static,
{
    let values: Vec<PossibleValue> = T::value_variants()
        .iter()
        .filter(|v| keep(v))
        .filter_map(ValueEnum::to_possible_value)
        .collect();
    PossibleValuesParser::new(values).map(|name: String| {
        <T as ValueEnum>::from_str(&name, false).expect("a possible value names a variant")
    })
}

/// `a, b or c`: the names of `values` for a message.
pub fn or_list<T: Copy>(values: &[T], name: fn(T) -> &'static str) -> String {
    let names: Vec<&str> = values.iter().map(|&v| name(v)).collect();
    match names.split_last() {
        Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
        _ => names.concat(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    named_enum! {
        /// A test enum.
        #[derive(Default)]
        Colour("colour") {
            /// The first.
            #[default]
            Red = "red",
            /// Not a Rust name.
            DarkGreen = "dark-green+",
            Blue = "blue",
        }
    }

    #[derive(Debug, Parser)]
    struct Cli {
        #[arg(long, value_enum, default_value_t = Colour::Red)]
        colour: Colour,
        #[arg(long, value_parser = subset::<Colour>(|c| *c != Colour::Blue))]
        warm: Option<Colour>,
    }

    #[test]
    fn one_name_each_in_serde_fromstr_and_clap() {
        for &c in Colour::ALL {
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(json, format!("\"{}\"", c.as_str()));
            assert_eq!(c.as_str().parse::<Colour>(), Ok(c));
            assert_eq!(c.to_string(), c.as_str());
            assert_eq!(c.to_possible_value().unwrap().get_name(), c.as_str());
        }
        assert_eq!(Colour::value_variants(), Colour::ALL);
        assert_eq!(Colour::default(), Colour::Red);
        let e = "green".parse::<Colour>().unwrap_err().to_string();
        assert_eq!(
            e,
            "unknown colour 'green': expected one of red, dark-green+, blue"
        );
        assert_eq!(
            or_list(Colour::ALL, Colour::as_str),
            "red, dark-green+ or blue"
        );
    }

    #[test]
    fn flags_take_the_names_and_a_subset_only_its_own() {
        let c = Cli::try_parse_from(["t", "--colour", "dark-green+"]).unwrap();
        assert_eq!((c.colour, c.warm), (Colour::DarkGreen, None));
        let c = Cli::try_parse_from(["t", "--warm", "red"]).unwrap();
        assert_eq!((c.colour, c.warm), (Colour::Red, Some(Colour::Red)));
        let e = Cli::try_parse_from(["t", "--warm", "blue"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("[possible values: red, dark-green+]"), "{e}");
        assert!(Cli::try_parse_from(["t", "--colour", "Red"]).is_err());
    }
}
