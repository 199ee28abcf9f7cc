//! The configuration reference against the code, and the documentation's links against the tree.
//!
//! - Every key `stu-hil run` accepts is a row of `docs/configuration.md`, and every row is a key
//!   it accepts. The keys in code are enumerated without the docs: a recording serde
//!   `Deserializer` drives `ConfigFile`'s own `Deserialize` impl and writes down the field names
//!   each `deserialize_struct` call receives, recursing into the sections and their tables.
//! - Every documented default, set in a TOML file and read by [`ConfigFile::parse`], gives
//!   exactly [`ConfigFile::default`]; every key documented as unset by default takes its
//!   documented example and then differs from the default.
//! - Every relative link in `README.md`, `CHANGELOG.md` and `docs/*.md` names a file that
//!   exists, and a `#fragment` into a Markdown file names one of its headings.
//! - Every page of `docs/` that a source file, test, benchmark or spec cites exists, and a
//!   section quoted after it (`docs/design.md "Data flow"`) is a heading of that page.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use serde::de::{
    self, DeserializeSeed, Deserializer, IntoDeserializer, MapAccess, SeqAccess, Visitor,
};
use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use stu_hil::config::ConfigFile;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const REFERENCE: &str = "docs/configuration.md";

/// The error of the recording deserializer (it never fails on its own).
#[derive(Debug)]
struct RecordError(String);

impl std::fmt::Display for RecordError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for RecordError {}

impl de::Error for RecordError {
    fn custom<T: std::fmt::Display>(msg: T) -> Self {
        Self(msg.to_string())
    }
}

/// A deserializer that answers every request with a plain value (zero, `false`, an empty list,
/// the text `auto`, the first variant of an enum) and records, as `prefix.field`, every field
/// name a struct asks for; a struct's fields are then fed back to it one by one, so nested
/// structs are visited too.
struct Recorder<'a> {
    prefix: String,
    seen: &'a RefCell<BTreeSet<String>>,
}

impl<'a> Recorder<'a> {
    fn child(&self, field: &str) -> Self {
        Self {
            prefix: format!("{}{field}.", self.prefix),
            seen: self.seen,
        }
    }
}

/// The fields of one struct, each as a key with a recorder as its value.
struct Fields<'a> {
    parent: Recorder<'a>,
    fields: &'static [&'static str],
    next: usize,
}

impl<'de> MapAccess<'de> for Fields<'_> {
    type Error = RecordError;

    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, RecordError> {
        match self.fields.get(self.next) {
            Some(field) => seed
                .deserialize(IntoDeserializer::<RecordError>::into_deserializer(*field))
                .map(Some),
            None => Ok(None),
        }
    }

    fn next_value_seed<V: DeserializeSeed<'de>>(
        &mut self,
        seed: V,
    ) -> Result<V::Value, RecordError> {
        let field = self.fields[self.next];
        self.next += 1;
        seed.deserialize(self.parent.child(field))
    }
}

/// `len` elements, each a recorder (a fixed-size array such as `euler123_deg`).
struct Elements<'a> {
    parent: &'a Recorder<'a>,
    left: usize,
}

impl<'de> SeqAccess<'de> for Elements<'_> {
    type Error = RecordError;

    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, RecordError> {
        if self.left == 0 {
            return Ok(None);
        }
        self.left -= 1;
        seed.deserialize(Recorder {
            prefix: self.parent.prefix.clone(),
            seen: self.parent.seen,
        })
        .map(Some)
    }
}

/// An empty list or table.
struct Empty;

impl<'de> SeqAccess<'de> for Empty {
    type Error = RecordError;

    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        _: T,
    ) -> Result<Option<T::Value>, RecordError> {
        Ok(None)
    }
}

impl<'de> MapAccess<'de> for Empty {
    type Error = RecordError;

    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        _: K,
    ) -> Result<Option<K::Value>, RecordError> {
        Ok(None)
    }

    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, _: V) -> Result<V::Value, RecordError> {
        Err(de::Error::custom("an empty table has no values"))
    }
}

macro_rules! answer {
    ($($method:ident => $visit:ident($($value:expr)?);)*) => {
        $(
            fn $method<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, RecordError> {
                visitor.$visit($($value)?)
            }
        )*
    };
}

impl<'de> Deserializer<'de> for Recorder<'_> {
    type Error = RecordError;

    answer! {
        // Untagged enums (`model.sigma`, `telecommand.listen`, the covariate scales) buffer
        // whatever comes; text is a value each of them takes.
        deserialize_any => visit_str("auto");
        deserialize_bool => visit_bool(false);
        deserialize_i8 => visit_u64(0);
        deserialize_i16 => visit_u64(0);
        deserialize_i32 => visit_u64(0);
        deserialize_i64 => visit_u64(0);
        deserialize_u8 => visit_u64(0);
        deserialize_u16 => visit_u64(0);
        deserialize_u32 => visit_u64(0);
        deserialize_u64 => visit_u64(0);
        deserialize_f32 => visit_f64(0.0);
        deserialize_f64 => visit_f64(0.0);
        deserialize_char => visit_char('a');
        deserialize_str => visit_str("auto");
        deserialize_string => visit_str("auto");
        deserialize_bytes => visit_bytes(&[]);
        deserialize_byte_buf => visit_bytes(&[]);
        deserialize_unit => visit_unit();
        deserialize_identifier => visit_str("auto");
        deserialize_ignored_any => visit_unit();
    }

    fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, RecordError> {
        // `Some`, so that a struct behind an `Option` is visited as well.
        visitor.visit_some(self)
    }

    fn deserialize_unit_struct<V: Visitor<'de>>(
        self,
        _: &'static str,
        visitor: V,
    ) -> Result<V::Value, RecordError> {
        visitor.visit_unit()
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _: &'static str,
        visitor: V,
    ) -> Result<V::Value, RecordError> {
        visitor.visit_newtype_struct(self)
    }

    fn deserialize_seq<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, RecordError> {
        visitor.visit_seq(Empty)
    }

    fn deserialize_tuple<V: Visitor<'de>>(
        self,
        len: usize,
        visitor: V,
    ) -> Result<V::Value, RecordError> {
        visitor.visit_seq(Elements {
            parent: &self,
            left: len,
        })
    }

    fn deserialize_tuple_struct<V: Visitor<'de>>(
        self,
        _: &'static str,
        len: usize,
        visitor: V,
    ) -> Result<V::Value, RecordError> {
        self.deserialize_tuple(len, visitor)
    }

    fn deserialize_map<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, RecordError> {
        visitor.visit_map(Empty)
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _: &'static str,
        fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, RecordError> {
        {
            let mut seen = self.seen.borrow_mut();
            for field in fields {
                seen.insert(format!("{}{field}", self.prefix));
            }
        }
        visitor.visit_map(Fields {
            parent: self,
            fields,
            next: 0,
        })
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _: &'static str,
        variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, RecordError> {
        let first = variants.first().copied().unwrap_or_default();
        visitor.visit_enum(IntoDeserializer::<RecordError>::into_deserializer(first))
    }
}

/// Every field path `ConfigFile` deserializes: `section`, `section.key`, `section.key.field`.
fn keys_in_code() -> BTreeSet<String> {
    let seen = RefCell::new(BTreeSet::new());
    let recorder = Recorder {
        prefix: String::new(),
        seen: &seen,
    };
    if let Err(e) = <ConfigFile as serde::Deserialize>::deserialize(recorder) {
        panic!("ConfigFile did not take the recorder's values: {e}");
    }
    seen.into_inner()
}

/// A row of the reference: its cells after the key.
struct Row {
    line: usize,
    cells: Vec<String>,
}

impl Row {
    fn default_cell(&self) -> &str {
        self.cells.get(1).map(String::as_str).unwrap_or_default()
    }
}

fn repo_file(path: &str) -> String {
    std::fs::read_to_string(Path::new(ROOT).join(path))
        .unwrap_or_else(|e| panic!("cannot read {path}: {e}"))
}

/// The rows `| `section.key` | type | default | range | meaning |` of the reference.
fn documented_keys() -> BTreeMap<String, Row> {
    let mut rows = BTreeMap::new();
    for (n, line) in repo_file(REFERENCE).lines().enumerate() {
        let Some(rest) = line.strip_prefix("| `") else {
            continue;
        };
        let Some((key, rest)) = rest.split_once("` |") else {
            continue;
        };
        // `section.key`: lower-case words joined by one dot (a flag row is no key row).
        let is_key = key.matches('.').count() == 1
            && key
                .chars()
                .all(|c| c == '.' || c == '_' || c.is_ascii_lowercase() || c.is_ascii_digit());
        if !is_key {
            continue;
        }
        let cells: Vec<String> = rest
            .trim_end()
            .trim_end_matches('|')
            .split('|')
            .map(|c| c.trim().to_string())
            .collect();
        assert!(
            cells.len() >= 4,
            "{REFERENCE}:{}: `{key}` needs type, default, range and meaning cells",
            n + 1
        );
        let row = Row { line: n + 1, cells };
        if let Some(first) = rows.insert(key.to_string(), row) {
            panic!(
                "{REFERENCE}: `{key}` is documented twice (lines {} and {})",
                first.line,
                n + 1
            );
        }
    }
    rows
}

/// The text of the first `code span` of a cell.
fn first_code_span(cell: &str) -> Option<&str> {
    let (_, rest) = cell.split_once('`')?;
    let (code, _) = rest.split_once('`')?;
    Some(code)
}

/// Parse `section.key = value` alone with the crate's parser.
fn parse_one(key: &str, value: &str) -> Result<ConfigFile, String> {
    let (section, name) = key.split_once('.').expect("section.key");
    let text = format!("[{section}]\n{name} = {value}\n");
    ConfigFile::parse(Path::new(REFERENCE), &text).map_err(|e| format!("{text}: {e}"))
}

#[test]
fn every_key_in_code_is_documented_and_every_documented_key_exists() {
    let code = keys_in_code();
    let docs = documented_keys();
    let code_keys: BTreeSet<&str> = code
        .iter()
        .filter(|k| k.matches('.').count() == 1)
        .map(String::as_str)
        .collect();
    assert!(
        code_keys.len() >= 80,
        "the recorder found only {} keys: {code_keys:?}",
        code_keys.len()
    );
    let doc_keys: BTreeSet<&str> = docs.keys().map(String::as_str).collect();
    let missing: Vec<_> = code_keys.difference(&doc_keys).collect();
    let unknown: Vec<_> = doc_keys.difference(&code_keys).collect();
    assert!(
        missing.is_empty() && unknown.is_empty(),
        "{REFERENCE} and the code disagree.\n  keys the config parser accepts but the reference \
         does not list: {missing:?}\n  keys the reference lists but the parser does not \
         accept: {unknown:?}"
    );
    // A key whose value is a table (a covariate axis): its row names every field.
    for nested in code.iter().filter(|k| k.matches('.').count() == 2) {
        let (parent, field) = nested.rsplit_once('.').expect("a nested key");
        let row = &docs[parent];
        assert!(
            row.cells
                .iter()
                .any(|c| c.contains(&format!("{field} =")) || c.contains(&format!("`{field}`"))),
            "{REFERENCE}:{}: `{parent}` does not name its field `{field}`",
            row.line
        );
    }
    // Every section has a heading.
    let reference = repo_file(REFERENCE);
    for section in code.iter().filter(|k| !k.contains('.')) {
        assert!(
            reference.contains(&format!("## `[{section}]`")),
            "{REFERENCE} has no heading ## `[{section}]`"
        );
    }
}

#[test]
fn every_documented_default_is_the_default_the_parser_gives() {
    let defaults = ConfigFile::default();
    let mut checked = 0;
    for (key, row) in documented_keys() {
        let cell = row.default_cell();
        let value = first_code_span(cell).unwrap_or_else(|| {
            panic!(
                "{REFERENCE}:{}: the default of `{key}` has no `value` (write `unset, e.g. \
                 `value`` for a key without a default)",
                row.line
            )
        });
        let parsed = parse_one(&key, value).unwrap_or_else(|e| {
            panic!("{REFERENCE}:{}: `{key}`: the parser refuses {e}", row.line)
        });
        if cell.starts_with("unset") {
            assert!(
                parsed != defaults,
                "{REFERENCE}:{}: `{key} = {value}` (the example) did not change anything",
                row.line
            );
        } else {
            assert!(
                parsed == defaults,
                "{REFERENCE}:{}: `{key} = {value}` is not the default",
                row.line
            );
        }
        checked += 1;
    }
    assert!(checked >= 80, "only {checked} rows checked");
}

/// GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens.
fn anchor(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter_map(|c| match c {
            ' ' => Some('-'),
            c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c),
            _ => None,
        })
        .collect()
}

/// The anchors of a Markdown file's headings (outside code blocks), duplicates numbered.
fn anchors(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    let mut fenced = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced || !line.starts_with('#') {
            continue;
        }
        let base = anchor(line.trim_start_matches('#'));
        let n = counts.entry(base.clone()).or_insert(0);
        out.insert(if *n == 0 {
            base.clone()
        } else {
            format!("{base}-{n}")
        });
        *n += 1;
    }
    out
}

/// The targets of `[text](target)` and `![alt](target)` links outside code.
fn link_targets(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut fenced = false;
    for (n, line) in text.lines().enumerate() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            continue;
        }
        // Inline code is not a link.
        let prose: String = line
            .split('`')
            .enumerate()
            .filter(|(i, _)| i % 2 == 0)
            .map(|(_, s)| s)
            .collect::<Vec<_>>()
            .join(" ");
        let mut rest = prose.as_str();
        while let Some(at) = rest.find("](") {
            let after = &rest[at + 2..];
            let Some(end) = after.find(')') else {
                break;
            };
            out.push((n + 1, after[..end].trim().to_string()));
            rest = &after[end..];
        }
    }
    out
}

#[test]
fn every_relative_link_in_the_documentation_resolves() {
    let root = Path::new(ROOT);
    let mut files: Vec<PathBuf> = vec![root.join("README.md"), root.join("CHANGELOG.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .expect("docs/")
        .map(|e| e.expect("a docs/ entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    docs.sort();
    assert!(docs.len() >= 8, "docs/ holds only {docs:?}");
    files.extend(docs);
    let mut checked = 0;
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap_or_else(|e| panic!("{file:?}: {e}"));
        let name = file
            .strip_prefix(root)
            .unwrap_or(file)
            .display()
            .to_string();
        for (line, target) in link_targets(&text) {
            if target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            let (path, fragment) = match target.split_once('#') {
                Some((p, f)) => (p, Some(f)),
                None => (target.as_str(), None),
            };
            let resolved = if path.is_empty() {
                file.clone()
            } else {
                file.parent().expect("a directory").join(path)
            };
            assert!(
                resolved.exists(),
                "{name}:{line}: the link `{target}` names {resolved:?}, which does not exist"
            );
            if let Some(fragment) = fragment {
                if resolved.extension().is_some_and(|x| x == "md") {
                    let heads = anchors(&std::fs::read_to_string(&resolved).unwrap_or_default());
                    assert!(
                        heads.contains(fragment),
                        "{name}:{line}: `{target}`: no heading with the anchor #{fragment} in \
                         {resolved:?}"
                    );
                }
            }
            checked += 1;
        }
    }
    assert!(checked >= 10, "only {checked} links found");
}

/// Files under `dir` (recursively) whose names end in one of `exts`, skipping build output.
fn source_files(dir: &Path, exts: &[&str], out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if path.is_dir() {
            if name != "target" && !name.starts_with('.') {
                source_files(&path, exts, out);
            }
        } else if exts.iter().any(|x| name.ends_with(x)) {
            out.push(path);
        }
    }
}

/// The headings of a Markdown file as text: `#` marks and backticks dropped.
fn heading_texts(text: &str) -> Vec<String> {
    text.lines()
        .filter(|l| l.starts_with('#'))
        .map(|l| {
            l.trim_start_matches('#')
                .replace('`', "")
                .trim()
                .to_string()
        })
        .collect()
}

#[test]
fn every_docs_page_the_code_cites_exists_with_the_section_it_names() {
    let root = Path::new(ROOT);
    let mut files = Vec::new();
    for dir in [
        "src",
        "sim",
        "tests",
        "benches",
        "examples",
        "scripts",
        "protocols",
    ] {
        source_files(&root.join(dir), &[".rs", ".md", ".py", ".json"], &mut files);
    }
    let mut checked = 0;
    for file in &files {
        let Ok(text) = std::fs::read_to_string(file) else {
            continue;
        };
        let name = file
            .strip_prefix(root)
            .unwrap_or(file)
            .display()
            .to_string();
        for (n, line) in text.lines().enumerate() {
            let mut rest = line;
            while let Some(at) = rest.find("docs/") {
                let after = &rest[at + "docs/".len()..];
                rest = after;
                let page: String = after
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
                    .collect();
                let page = page.trim_end_matches('.');
                if !page.ends_with(".md") || page.contains('/') {
                    continue;
                }
                let path = root.join("docs").join(page);
                let doc = std::fs::read_to_string(&path).unwrap_or_else(|_| {
                    panic!("{name}:{}: cites docs/{page}, which does not exist", n + 1)
                });
                checked += 1;
                // A quoted section after the page (`, "Section"`, ` "Section"` or ` ("Section")`):
                // some heading of the page starts with its text.
                let tail = after[page.len()..].trim_start_matches('`');
                let spaced = tail.trim_start_matches([',', ' ', '(']);
                // A quote right after the name closes a string literal: no section.
                let quoted = (spaced.len() < tail.len())
                    .then(|| spaced.strip_prefix('"'))
                    .flatten();
                if let Some(quoted) = quoted {
                    if let Some((section, _)) = quoted.split_once('"') {
                        assert!(
                            heading_texts(&doc).iter().any(|h| h.starts_with(section)),
                            "{name}:{}: docs/{page} has no section \"{section}\"",
                            n + 1
                        );
                    }
                }
            }
        }
    }
    assert!(checked >= 10, "only {checked} citations of docs/ found");
}
