//! Where a key lives in a TOML file: every refusal of a scenario, rig profile or calibration
//! names the file, the line and the key.
//!
//! Parse errors come with a span from the `toml` crate. Validation errors (a value out of its
//! physical range, two settings that contradict each other) are found after deserialization
//! and name a dotted key path (`plant.area1_cm2`, `fault[1].at_s`); [`SourceFile::locate`]
//! finds that key's line in the file through `toml`'s spanned document ([`toml::de::DeTable`]).

use std::fmt;
use std::path::{Path, PathBuf};

use toml::de::{DeTable, DeValue};

/// A TOML file's path and text.
#[derive(Clone, Debug, PartialEq)]
pub struct SourceFile {
    pub path: PathBuf,
    pub text: String,
}

/// 1-based line and column of a byte offset.
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rfind('\n').map_or(offset + 1, |i| offset - i);
    (line, column)
}

/// One step of a key path: a table key, or an index into an array (of tables).
#[derive(Clone, Debug, PartialEq, Eq)]
enum Step<'a> {
    Key(&'a str),
    Index(usize),
}

/// `fault[1].at_s` -> [Key(fault), Index(1), Key(at_s)].
fn steps(path: &str) -> Vec<Step<'_>> {
    let mut out = Vec::new();
    for part in path.split('.') {
        let mut rest = part;
        if let Some(i) = rest.find('[') {
            if i > 0 {
                out.push(Step::Key(&rest[..i]));
            }
            rest = &rest[i..];
            while let Some(close) = rest.find(']') {
                if let Ok(n) = rest[1..close].parse() {
                    out.push(Step::Index(n));
                }
                rest = &rest[close + 1..];
                if !rest.starts_with('[') {
                    break;
                }
            }
        } else if !rest.is_empty() {
            out.push(Step::Key(rest));
        }
    }
    out
}

impl SourceFile {
    /// Reads a file (bounded: at most [`MAX_TOML_BYTES`]; a FIFO or device is refused).
    pub fn read(path: &Path) -> Result<SourceFile, InputError> {
        let meta = std::fs::metadata(path).map_err(|e| InputError::io(path, &e))?;
        if !meta.is_file() {
            return Err(InputError::file(
                path,
                "not a regular file (a directory, FIFO or device cannot be a TOML file)",
            ));
        }
        if meta.len() > MAX_TOML_BYTES {
            return Err(InputError::file(
                path,
                &format!(
                    "{} bytes; a TOML input is at most {} bytes",
                    meta.len(),
                    MAX_TOML_BYTES
                ),
            ));
        }
        let text = std::fs::read_to_string(path).map_err(|e| InputError::io(path, &e))?;
        Ok(SourceFile {
            path: path.to_path_buf(),
            text,
        })
    }

    /// The directory relative paths in this file refer to.
    pub fn dir(&self) -> &Path {
        self.path.parent().unwrap_or(Path::new("."))
    }

    /// A path written in this file, relative to the file's directory.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.dir().join(p)
        }
    }

    /// The line and column of the key at `path` (e.g. `plant.area1_cm2`, `fault[0].at_s`); for
    /// a key that is absent, its nearest present parent; `None` if even the first step is absent.
    pub fn locate(&self, path: &str) -> Option<(usize, usize)> {
        let doc = DeTable::parse(&self.text).ok()?;
        let mut table: &DeTable<'_> = doc.get_ref();
        let mut found: Option<usize> = None;
        let steps = steps(path);
        let mut i = 0;
        while i < steps.len() {
            let Step::Key(k) = steps[i] else { break };
            let Some((key, value)) = table.get_key_value(k) else {
                break;
            };
            found = Some(key.span().start);
            let mut v = value;
            i += 1;
            while let Some(Step::Index(n)) = steps.get(i) {
                let DeValue::Array(a) = v.get_ref() else {
                    break;
                };
                let Some(item) = a.get(*n) else { break };
                found = Some(item.span().start);
                v = item;
                i += 1;
            }
            match v.get_ref() {
                DeValue::Table(t) => table = t,
                _ => break,
            }
        }
        found.map(|off| line_col(&self.text, off))
    }

    /// An error at the key `path` of this file.
    pub fn invalid(&self, key: &str, reason: impl Into<String>) -> InputError {
        InputError {
            path: self.path.clone(),
            location: self.locate(key),
            key: Some(key.to_string()),
            reason: reason.into(),
        }
    }

    /// Deserializes the whole file; a parse or schema error names the line, column and key.
    pub fn parse<T: serde::de::DeserializeOwned>(&self) -> Result<T, InputError> {
        toml::from_str(&self.text).map_err(|e| self.toml_error(&e))
    }

    /// A `toml` error of this file's text.
    pub fn toml_error(&self, e: &toml::de::Error) -> InputError {
        InputError {
            path: self.path.clone(),
            location: e.span().map(|s| line_col(&self.text, s.start)),
            key: None,
            reason: e.message().trim().to_string(),
        }
    }

    /// The keys present in the table `[name]` of this file (empty if the table is absent).
    pub fn table_keys(&self, name: &str) -> Vec<String> {
        let Ok(doc) = DeTable::parse(&self.text) else {
            return Vec::new();
        };
        match doc.get_ref().get(name).map(|v| v.get_ref()) {
            Some(DeValue::Table(t)) => t.keys().map(|k| k.get_ref().to_string()).collect(),
            _ => Vec::new(),
        }
    }
}

/// Largest TOML input read (scenario, rig profile, calibration): far above any real file,
/// small enough that a wrong path (a log, a disk image) is refused before it is read.
pub const MAX_TOML_BYTES: u64 = 16 << 20;

/// A refused input: the file, the line and column when known, the key when known, and why.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub struct InputError {
    pub path: PathBuf,
    pub location: Option<(usize, usize)>,
    pub key: Option<String>,
    pub reason: String,
}

impl InputError {
    /// An error about the file as a whole.
    pub fn file(path: &Path, reason: &str) -> InputError {
        InputError {
            path: path.to_path_buf(),
            location: None,
            key: None,
            reason: reason.to_string(),
        }
    }

    fn io(path: &Path, e: &std::io::Error) -> InputError {
        InputError::file(path, &format!("cannot read: {e}"))
    }
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.path.display())?;
        if let Some((line, column)) = self.location {
            write!(f, ": line {line}, column {column}")?;
        }
        // Messages that already start with the key (`plant.area1_cm2 must be > 0`) say it once.
        if let Some(k) = &self.key
            && !self.reason.starts_with(k.as_str())
        {
            write!(f, ": {k}")?;
        }
        write!(f, ": {}", self.reason)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn src(text: &str) -> SourceFile {
        SourceFile {
            path: PathBuf::from("s.toml"),
            text: text.to_string(),
        }
    }

    #[test]
    fn keys_in_tables_and_arrays_of_tables_are_found_by_line() {
        let s = src(
            "name = \"x\"\n[plant]\narea1_cm2 = -3\n\n[[fault]]\nkind = \"leak\"\n[[fault]]\nkind = \"pump\"\nat_s = 5\n",
        );
        assert_eq!(s.locate("name"), Some((1, 1)));
        assert_eq!(s.locate("plant.area1_cm2"), Some((3, 1)));
        assert_eq!(s.locate("fault[1].at_s"), Some((9, 1)));
        // An absent key: its nearest present parent (the [[fault]] header).
        assert_eq!(s.locate("fault[0].at_s").map(|l| l.0), Some(5));
        assert_eq!(s.locate("controller.kind"), None);
        let e = s.invalid("plant.area1_cm2", "must be > 0, got -3");
        assert_eq!(
            e.to_string(),
            "s.toml: line 3, column 1: plant.area1_cm2: must be > 0, got -3"
        );
    }

    #[test]
    fn table_keys_lists_what_the_file_sets() {
        let s = src("[sensors]\nperiod_ms = 50\nlevel_noise_cm = 0.1\n");
        let mut keys = s.table_keys("sensors");
        keys.sort();
        assert_eq!(keys, ["level_noise_cm", "period_ms"]);
        assert!(s.table_keys("plant").is_empty());
    }

    #[test]
    fn a_fifo_or_directory_is_refused_without_reading() {
        let e = SourceFile::read(Path::new("/")).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
    }
}
