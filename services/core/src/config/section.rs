//! One place per config key: [`config_section!`] declares a section's keys, each with its doc, its
//! type, its default and, for numbers, its range. From that one declaration come the struct (its
//! serde form), its `Default`, its range check, and the documented TOML that `brace config
//! --defaults` prints and config/brace.toml holds.

/// A key of a section: its name, its doc (one entry per line), and the range a number (or each
/// element of an array of numbers) must lie in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyDoc {
    pub key: &'static str,
    pub doc: &'static [&'static str],
    pub range: Option<(f64, f64)>,
}

/// A config section declared with [`config_section!`].
pub trait Section {
    /// What the section configures, one entry per line.
    fn doc(&self) -> &'static [&'static str];
    /// Its keys in the order they are documented.
    fn keys(&self) -> &'static [KeyDoc];
    /// Its values, key by key.
    fn to_table(&self) -> Result<toml::Table, String>;
    /// Every number within its key's range (`section` names the section in the error).
    fn check_ranges(&self, section: &str) -> Result<(), String>;
}

/// The numbers a value holds, each with the suffix that names it (`[i]` for an array's elements).
pub trait Numbers {
    fn numbers(&self) -> Vec<(String, f64)>;
}

macro_rules! scalar_numbers {
    ($($t:ty),*) => {$(
        impl Numbers for $t {
            fn numbers(&self) -> Vec<(String, f64)> {
                vec![(String::new(), *self as f64)]
            }
        }
    )*};
}
scalar_numbers!(f64, usize, u32, u16);

impl<const N: usize> Numbers for [f64; N] {
    fn numbers(&self) -> Vec<(String, f64)> {
        self.iter().enumerate().map(|(i, v)| (format!("[{i}]"), *v)).collect()
    }
}

impl Numbers for Vec<usize> {
    fn numbers(&self) -> Vec<(String, f64)> {
        self.iter().enumerate().map(|(i, v)| (format!("[{i}]"), *v as f64)).collect()
    }
}

/// `value`'s numbers must be finite and within `[lo, hi]`.
pub fn check_range(section: &str, key: &str, value: &impl Numbers, lo: f64, hi: f64) -> Result<(), String> {
    for (suffix, v) in value.numbers() {
        if !(v.is_finite() && (lo..=hi).contains(&v)) {
            return Err(format!("{section}.{key}{suffix} = {v} must be in [{lo}, {hi}]"));
        }
    }
    Ok(())
}

/// Declares a config section:
///
/// ```ignore
/// config_section! {
///     /// What the section configures.
///     #[derive(Copy)]
///     pub struct ExampleConfig {
///         /// What the key does, its unit.
///         pub gain: f64 = 0.3, range(0.0, 1.0);
///         /// A key without a range.
///         pub enabled: bool = true;
///     }
/// }
/// ```
///
/// Every key needs a doc; the section's doc comes before its extra derives.
macro_rules! config_section {
    (
        $(#[doc = $section_doc:literal])+
        $(#[derive($($derive:ident),+)])?
        pub struct $name:ident {
            $(
                $(#[doc = $doc:literal])+
                pub $field:ident : $ty:ty = $default:expr $(, range($lo:literal, $hi:literal))? ;
            )*
        }
    ) => {
        $(#[doc = $section_doc])+
        #[derive(Debug, Clone, serde::Deserialize, serde::Serialize, PartialEq $($(, $derive)+)?)]
        #[serde(deny_unknown_fields, default)]
        pub struct $name {
            $(
                $(#[doc = $doc])+
                pub $field: $ty,
            )*
        }

        impl Default for $name {
            fn default() -> Self {
                $name { $($field: $default,)* }
            }
        }

        impl $crate::config::section::Section for $name {
            fn doc(&self) -> &'static [&'static str] {
                &[$($section_doc),+]
            }

            fn keys(&self) -> &'static [$crate::config::section::KeyDoc] {
                &[$(
                    $crate::config::section::KeyDoc {
                        key: stringify!($field),
                        doc: &[$($doc),+],
                        range: config_section!(@range $($lo, $hi)?),
                    },
                )*]
            }

            fn to_table(&self) -> Result<toml::Table, String> {
                toml::Table::try_from(self).map_err(|e| e.to_string())
            }

            #[allow(unused_variables)]
            fn check_ranges(&self, section: &str) -> Result<(), String> {
                $($(
                    $crate::config::section::check_range(section, stringify!($field), &self.$field, $lo as f64, $hi as f64)?;
                )?)*
                Ok(())
            }
        }
    };
    (@range) => { None };
    (@range $lo:literal, $hi:literal) => { Some(($lo as f64, $hi as f64)) };
}

/// A section's keys as documented TOML: `[path]`, the section's doc, then each key's doc, its
/// range, and its value in `values` (the section serialized).
pub fn render_section(out: &mut String, path: &str, section: &dyn Section) -> Result<(), String> {
    let table = section.to_table().map_err(|e| format!("[{path}]: {e}"))?;
    out.push_str(&format!("\n[{path}]\n"));
    for line in section.doc() {
        out.push_str(&comment(line));
    }
    out.push('\n');
    render_keys(out, section.keys(), &table)
}

/// Each of `keys` with its doc, its range and its value in `table`, in the order of `keys`.
pub fn render_keys(out: &mut String, keys: &[KeyDoc], table: &toml::Table) -> Result<(), String> {
    for key in keys {
        for line in key.doc {
            out.push_str(&comment(line));
        }
        if let Some((lo, hi)) = key.range {
            out.push_str(&format!("# Range: {} to {}.\n", number(lo), number(hi)));
        }
        let value = table.get(key.key).ok_or_else(|| format!("{}: no value", key.key))?;
        out.push_str(&format!("{} = {}\n", key.key, value));
    }
    if let Some(extra) = table.keys().find(|k| !keys.iter().any(|d| d.key == k.as_str())) {
        return Err(format!("{extra}: not documented"));
    }
    Ok(())
}

/// A doc line as a TOML comment (the doc's leading space kept, trailing spaces dropped).
fn comment(line: &str) -> String {
    format!("#{}\n", line.trim_end())
}

/// A range bound as a person writes it: integers without a point, small numbers with an exponent.
fn number(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else if v.abs() < 1e-3 {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}
