//! Located errors for experiment files: a [`Diagnostic`] says what is wrong, at which key, where
//! (a span of the file, or the command-line / environment override that supplied the value), and
//! what was expected. [`Source`] maps between key paths and spans of the TOML text and renders
//! diagnostics the way cargo renders TOML errors: `FILE:LINE:COL`, the line, a caret under the span.

use std::fmt::Write as _;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// One segment of a key path: a table key or an array index.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Seg {
    Key(String),
    Index(usize),
}

/// A key path into the document, e.g. `sweep.grid."critic.variant"[2]`.
#[derive(Debug, Clone, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct KeyPath(pub Vec<Seg>);

impl KeyPath {
    /// Splits a dotted field path (`critic.variant`) into keys.
    pub fn dotted(path: &str) -> KeyPath {
        KeyPath(path.split('.').map(|k| Seg::Key(k.to_string())).collect())
    }
    pub fn key(mut self, k: impl Into<String>) -> KeyPath {
        self.0.push(Seg::Key(k.into()));
        self
    }
    pub fn index(mut self, i: usize) -> KeyPath {
        self.0.push(Seg::Index(i));
        self
    }
    pub fn join(mut self, other: &KeyPath) -> KeyPath {
        self.0.extend(other.0.iter().cloned());
        self
    }
}

impl std::fmt::Display for KeyPath {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, seg) in self.0.iter().enumerate() {
            match seg {
                Seg::Key(k) => {
                    if i > 0 {
                        f.write_str(".")?;
                    }
                    let bare = !k.is_empty() && k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
                    if bare { f.write_str(k)? } else { write!(f, "\"{k}\"")? }
                }
                Seg::Index(n) => write!(f, "[{n}]")?,
            }
        }
        Ok(())
    }
}

/// Where a diagnostic points.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Location {
    /// A byte span of the experiment file.
    Span(Range<usize>),
    /// A value that came from outside the file: `--set k=v`, an environment variable, `--profile`.
    Override(String),
    /// The value is the default (no layer set it).
    Default,
    /// The file as a whole.
    File,
}

/// One problem with an experiment.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Diagnostic {
    pub message: String,
    pub key: Option<String>,
    pub location: Location,
    /// Extra lines: what was expected, a hint.
    pub notes: Vec<String>,
}

impl Diagnostic {
    pub fn new(message: impl Into<String>, location: Location) -> Diagnostic {
        Diagnostic { message: message.into(), key: None, location, notes: Vec::new() }
    }
    pub fn with_key(mut self, key: impl ToString) -> Diagnostic {
        self.key = Some(key.to_string());
        self
    }
    pub fn note(mut self, note: impl Into<String>) -> Diagnostic {
        self.notes.push(note.into());
        self
    }
}

/// The experiment file's text with its parsed, span-carrying document.
pub struct Source {
    pub path: PathBuf,
    pub text: String,
    pub doc: Option<toml_edit::ImDocument<String>>,
}

impl Source {
    pub fn new(path: &Path, text: String) -> Source {
        Source { path: path.to_path_buf(), text, doc: None }
    }

    /// Span of the value at `path` (or of its key when the value is a table).
    pub fn span_of(&self, path: &KeyPath) -> Option<Range<usize>> {
        let doc = self.doc.as_ref()?;
        let mut item = doc.as_item();
        let mut key_span = None;
        for seg in &path.0 {
            match seg {
                Seg::Key(k) => {
                    let table = item.as_table_like()?;
                    let (key, next) = table.get_key_value(k)?;
                    key_span = key.span();
                    item = next;
                }
                Seg::Index(i) => {
                    if let Some(array) = item.as_array() {
                        let value = array.get(*i)?;
                        return value.span().or(key_span);
                    }
                    let tables = item.as_array_of_tables()?;
                    let table = tables.get(*i)?;
                    return table.span().or(key_span);
                }
            }
        }
        match item {
            toml_edit::Item::Table(t) => key_span.or_else(|| t.span()),
            other => other.span().or(key_span),
        }
    }

    /// Span of the key at `path` (falls back to the value's span).
    pub fn key_span_of(&self, path: &KeyPath) -> Option<Range<usize>> {
        let doc = self.doc.as_ref()?;
        let (last, parent) = path.0.split_last()?;
        let Seg::Key(last) = last else { return self.span_of(path) };
        let mut item = doc.as_item();
        for seg in parent {
            match seg {
                Seg::Key(k) => item = item.as_table_like()?.get(k)?,
                Seg::Index(_) => return self.span_of(path),
            }
        }
        item.as_table_like()?.get_key_value(last)?.0.span()
    }

    /// The innermost key path whose key or value contains byte `offset`.
    pub fn path_at(&self, offset: usize) -> Option<KeyPath> {
        fn search(item: &toml_edit::Item, offset: usize, path: &KeyPath) -> Option<KeyPath> {
            let contains = |span: Option<Range<usize>>| span.is_some_and(|s| s.contains(&offset));
            if let Some(table) = item.as_table_like() {
                for (k, child) in table.iter() {
                    let child_path = path.clone().key(k);
                    if let Some((key, _)) = table.get_key_value(k)
                        && contains(key.span())
                    {
                        return Some(child_path);
                    }
                    if let Some(found) = search(child, offset, &child_path) {
                        return Some(found);
                    }
                }
                return contains(item.span()).then(|| path.clone());
            }
            if let Some(array) = item.as_array() {
                for (i, value) in array.iter().enumerate() {
                    let child = toml_edit::Item::Value(value.clone());
                    if let Some(found) = search(&child, offset, &path.clone().index(i)) {
                        return Some(found);
                    }
                }
            }
            if let Some(tables) = item.as_array_of_tables() {
                for (i, table) in tables.iter().enumerate() {
                    let child = toml_edit::Item::Table(table.clone());
                    if let Some(found) = search(&child, offset, &path.clone().index(i)) {
                        return Some(found);
                    }
                }
            }
            contains(item.span()).then(|| path.clone())
        }
        let doc = self.doc.as_ref()?;
        search(doc.as_item(), offset, &KeyPath::default()).filter(|p| !p.0.is_empty())
    }

    /// 1-based line and column (in characters) of byte `offset`.
    pub fn line_col(&self, offset: usize) -> (usize, usize) {
        let offset = offset.min(self.text.len());
        let before = &self.text[..offset];
        let line = before.matches('\n').count() + 1;
        let line_start = before.rfind('\n').map_or(0, |i| i + 1);
        (line, before[line_start..].chars().count() + 1)
    }

    /// Renders diagnostics, cargo style.
    pub fn render(&self, diagnostics: &[Diagnostic]) -> String {
        let mut out = String::new();
        for d in diagnostics {
            render_one(self, d, &mut out);
        }
        out
    }
}

fn render_one(source: &Source, d: &Diagnostic, out: &mut String) {
    let path = source.path.display();
    let _ = writeln!(out, "error: {}", d.message);
    match &d.location {
        Location::Span(span) => {
            let (line, col) = source.line_col(span.start);
            let line_text = source.text.lines().nth(line - 1).unwrap_or("");
            let gutter = line.to_string().len();
            let pad = " ".repeat(gutter);
            let _ = writeln!(out, "{pad}--> {path}:{line}:{col}");
            let _ = writeln!(out, "{pad} |");
            let _ = writeln!(out, "{line} | {line_text}");
            // The caret covers the span, clipped to the line.
            let line_chars = line_text.chars().count();
            let span_text = &source.text[span.start.min(source.text.len())..span.end.min(source.text.len())];
            let span_chars = span_text.lines().next().unwrap_or("").chars().count().max(1);
            let width = span_chars.min(line_chars.saturating_sub(col - 1).max(1));
            let _ = writeln!(out, "{pad} | {}{}", " ".repeat(col - 1), "^".repeat(width));
            write_notes(d, &pad, out);
        }
        Location::Override(what) => {
            let _ = writeln!(out, "  --> {what}");
            write_notes(d, " ", out);
        }
        Location::Default => {
            let _ = writeln!(out, "  --> {path} (default value, not set in the file)");
            write_notes(d, " ", out);
        }
        Location::File => {
            let _ = writeln!(out, "  --> {path}");
            write_notes(d, " ", out);
        }
    }
    out.push('\n');
}

fn write_notes(d: &Diagnostic, pad: &str, out: &mut String) {
    if let Some(key) = &d.key {
        let _ = writeln!(out, "{pad} = key: {key}");
    }
    for note in &d.notes {
        let _ = writeln!(out, "{pad} = {note}");
    }
}

/// Edit distance between two strings (Levenshtein, by characters).
pub fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            let substitute = prev[j] + usize::from(ca != *cb);
            cur[j + 1] = substitute.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

/// The candidate closest to `word`, if it is close enough to be a plausible typo.
pub fn closest<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let limit = (word.chars().count() / 3).max(2);
    candidates
        .into_iter()
        .map(|c| (edit_distance(word, c), c))
        .filter(|(d, _)| *d <= limit)
        .min_by_key(|(d, c)| (*d, c.len()))
        .map(|(_, c)| c)
}

/// Rewrites a serde error message into a user-facing one, with the did-you-mean hint.
///
/// serde's derive writes ``unknown field `x`, expected one of `a`, `b` `` and
/// ``unknown variant `x`, expected one of `a`, `b` ``: those are parsed back into their parts.
pub fn from_serde_message(message: &str, key: Option<&KeyPath>, location: Location) -> Diagnostic {
    let message = message
        .trim()
        .replace("a nonzero u32", "a positive integer")
        .replace("invalid value signed int", "invalid value: integer")
        .replace("invalid value unsigned int", "invalid value: integer");
    let key_text = key.map(|k| k.to_string());
    for (prefix, what) in [("unknown field `", "field"), ("unknown variant `", "value")] {
        let Some(rest) = message.strip_prefix(prefix) else { continue };
        let Some((word, tail)) = rest.split_once('`') else { continue };
        let expected = parse_expected(tail);
        let mut text = match (what, &key_text) {
            ("field", _) => format!("unknown field `{word}`"),
            (_, Some(k)) => format!("invalid value `{word}` for `{k}`"),
            _ => format!("invalid value `{word}`"),
        };
        if let Some(best) = closest(word, expected.iter().map(String::as_str)) {
            let _ = write!(text, ", did you mean `{best}`?");
        }
        let mut d = Diagnostic::new(text, location);
        if let Some(k) = key_text {
            d = d.with_key(k);
        }
        if !expected.is_empty() {
            let noun = if what == "field" { "fields" } else { "values" };
            d = d.note(format!("expected one of the {noun}: {}", expected.join(", ")));
        } else if what == "field" {
            d = d.note("this table takes no fields");
        }
        return d;
    }
    let text = match &key_text {
        Some(k) if message.starts_with("missing field") => format!("{message} (required)"),
        Some(k) => match message.strip_prefix("invalid type: ") {
            Some(rest) => format!("wrong type for `{k}`: {rest}"),
            None => format!("invalid value for `{k}`: {}", message.strip_prefix("invalid value: ").unwrap_or(&message)),
        },
        None => message.to_string(),
    };
    let mut d = Diagnostic::new(text, location);
    if let Some(k) = key_text {
        d = d.with_key(k);
    }
    d
}

fn parse_expected(tail: &str) -> Vec<String> {
    let Some(list) = tail.split_once("expected").map(|(_, l)| l) else { return Vec::new() };
    list.split('`').skip(1).step_by(2).map(str::to_string).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edit_distance_counts_single_edits() {
        assert_eq!(edit_distance("variant", "variant"), 0);
        assert_eq!(edit_distance("varient", "variant"), 1);
        assert_eq!(edit_distance("", "abc"), 3);
        assert_eq!(edit_distance("kitten", "sitting"), 3);
    }

    #[test]
    fn closest_rejects_far_candidates() {
        assert_eq!(closest("varient", ["expectile", "variant", "gamma"]), Some("variant"));
        assert_eq!(closest("zzzzzz", ["expectile", "variant"]), None);
    }

    #[test]
    fn serde_unknown_field_message_is_parsed() {
        let d = from_serde_message(
            "unknown field `varient`, expected one of `variant`, `expectile`",
            Some(&KeyPath::dotted("critic.varient")),
            Location::File,
        );
        assert_eq!(d.message, "unknown field `varient`, did you mean `variant`?");
        assert_eq!(d.notes, vec!["expected one of the fields: variant, expectile"]);
    }

    #[test]
    fn key_paths_quote_dotted_keys() {
        let p = KeyPath::dotted("sweep.grid").key("critic.variant").index(2);
        assert_eq!(p.to_string(), "sweep.grid.\"critic.variant\"[2]");
    }

    #[test]
    fn spans_and_paths_round_trip() {
        let text = "name = \"x\"\n[critic]\nvariant = \"pacl\"\n[sweep.grid]\n\"inference.candidates\" = [1, 4]\n";
        let mut source = Source::new(Path::new("x.toml"), text.to_string());
        source.doc = Some(toml_edit::ImDocument::parse(text.to_string()).unwrap());
        let span = source.span_of(&KeyPath::dotted("critic.variant")).unwrap();
        assert_eq!(&text[span.clone()], "\"pacl\"");
        assert_eq!(source.path_at(span.start).unwrap().to_string(), "critic.variant");
        let axis = KeyPath::dotted("sweep.grid").key("inference.candidates").index(1);
        let span = source.span_of(&axis).unwrap();
        assert_eq!(&text[span.clone()], "4");
        assert_eq!(source.path_at(span.start).unwrap(), axis);
        assert_eq!(source.line_col(span.start), (5, 30));
    }
}
