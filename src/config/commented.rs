//! A whole [`SlamConfig`] as TOML with its documentation (`densa config`).
//!
//! The docs are the fields' own doc comments, read from the JSON schema that
//! `schemars::JsonSchema` derives from them (each property's `description`), so they cannot
//! drift from the code. Each section is written as a `[table]` in field order: a field's doc
//! as `#` lines above `key = value`, enum values inline, nested structs as their own
//! `[section.field]` tables. An optional field that is unset is written commented out with
//! the value of [`super::overlay::key_reference`], so every key appears. Rustdoc link syntax is
//! reduced to the code span (`` [`X`] `` → `` `X` ``).

use super::overlay::{is_enum_key, key_reference, to_table};
use super::{ConfigError, SlamConfig};
use serde_json::Value as Json;

/// Width of the comment lines, characters.
const WIDTH: usize = 96;

/// See [`SlamConfig::to_commented_toml`].
pub(super) fn to_commented_toml(config: &SlamConfig) -> Result<String, ConfigError> {
    let schema = schemars::schema_for!(SlamConfig);
    let root = schema.as_value();
    let table = to_table(config)?;
    let reference = key_reference()?;
    let mut out = String::new();
    comment(
        &mut out,
        "densa configuration. Given to `--config`, a file overlays the preset: only the keys it \
         names change. A commented-out `key = value` line is an optional setting that is unset.",
    );
    for (key, reference) in &reference {
        let (Some(toml::Value::Table(section)), toml::Value::Table(reference)) =
            (table.get(key), reference)
        else {
            continue;
        };
        write_section(&mut out, root, root, key, key, section, reference);
    }
    Ok(out)
}

/// The field docs of every key of a configuration's TOML form, by dotted path, `None` where a
/// field has no doc comment.
#[cfg(test)]
fn key_docs() -> Result<Vec<(String, Option<String>)>, ConfigError> {
    let schema = schemars::schema_for!(SlamConfig);
    let root = schema.as_value();
    let mut docs = Vec::new();
    collect_docs(root, root, &key_reference()?, "", &mut docs);
    Ok(docs)
}

#[cfg(test)]
fn collect_docs(
    root: &Json,
    node: &Json,
    table: &toml::Table,
    prefix: &str,
    docs: &mut Vec<(String, Option<String>)>,
) {
    for (key, value) in table {
        let path = join(prefix, key);
        let child = property(root, node, key);
        docs.push((path.clone(), child.and_then(description)));
        if let (Some(child), toml::Value::Table(t)) = (child, value)
            && !is_enum_key(&path)
        {
            collect_docs(root, child, t, &path, docs);
        }
    }
}

fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

/// Writes `[path]` (documented by the property `key` of `parent`) with its values, then its
/// nested struct tables.
fn write_section(
    out: &mut String,
    root: &Json,
    parent: &Json,
    key: &str,
    path: &str,
    table: &toml::Table,
    reference: &toml::Table,
) {
    let node = property(root, parent, key);
    if !out.is_empty() {
        out.push('\n');
    }
    if let Some(doc) = node.and_then(description) {
        comment(out, &doc);
    }
    out.push_str(&format!("[{path}]\n"));
    let Some(node) = node else { return };
    let mut nested = Vec::new();
    for (k, r) in reference {
        let child_path = join(path, k);
        let value = table.get(k);
        let is_struct = matches!(r, toml::Value::Table(_)) && !is_enum_key(&child_path);
        if let (true, Some(toml::Value::Table(t)), toml::Value::Table(rt)) = (is_struct, value, r) {
            nested.push((k, t, rt, child_path));
            continue;
        }
        let child = property(root, node, k);
        if let Some(doc) = child.and_then(description) {
            comment(out, &doc);
        }
        if let Some(values) = child.map(|c| allowed_values(root, c))
            && !values.is_empty()
        {
            comment(out, &format!("One of: {}.", values.join(", ")));
        }
        let single = child.is_some_and(|c| is_single_precision(root, c));
        match value {
            Some(v) => out.push_str(&format!("{k} = {}\n", inline(v, single))),
            None => out.push_str(&format!("# {k} = {}\n", inline(r, single))),
        }
    }
    for (k, t, rt, child_path) in nested {
        write_section(out, root, node, k, &child_path, t, rt);
    }
}

/// A value on one line (tables inline). Finite floats are written as their shortest
/// round-trip decimal, of the `f32` when `single` (an `f32` field, which TOML holds widened to
/// `f64`), so that they read back to the same value.
fn inline(v: &toml::Value, single: bool) -> String {
    match v {
        toml::Value::Float(x) if x.is_finite() && single => format!("{:?}", *x as f32),
        toml::Value::Float(x) if x.is_finite() => format!("{x:?}"),
        _ => v.to_string(),
    }
}

/// Whether a property is an `f32` (JSON schema format `float`).
fn is_single_precision(root: &Json, node: &Json) -> bool {
    resolve(root, node).get("format").and_then(Json::as_str) == Some("float")
}

/// Follows a `$ref` into the schema's `$defs`.
fn resolve<'a>(root: &'a Json, node: &'a Json) -> &'a Json {
    match node
        .get("$ref")
        .and_then(Json::as_str)
        .and_then(|r| r.strip_prefix("#/$defs/"))
        .and_then(|name| root.get("$defs")?.get(name))
    {
        Some(def) => resolve(root, def),
        None => node,
    }
}

/// The schema of property `key` of `node`, looked up through `$ref` and the alternatives of
/// `oneOf` / `anyOf` / `allOf` (enums and optional values).
fn property<'a>(root: &'a Json, node: &'a Json, key: &str) -> Option<&'a Json> {
    let node = resolve(root, node);
    if let Some(p) = node.get("properties").and_then(|p| p.get(key)) {
        return Some(p);
    }
    ["oneOf", "anyOf", "allOf"]
        .iter()
        .filter_map(|k| node.get(*k).and_then(Json::as_array))
        .flatten()
        .find_map(|alt| property(root, alt, key))
}

/// A property's own doc comment (not its type's).
fn description(node: &Json) -> Option<String> {
    node.get("description")
        .and_then(Json::as_str)
        .map(str::to_string)
}

/// The string values an enum property takes, empty for other properties.
fn allowed_values(root: &Json, node: &Json) -> Vec<String> {
    let node = resolve(root, node);
    if let Some(values) = node.get("enum").and_then(Json::as_array) {
        return values
            .iter()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect();
    }
    if let Some(c) = node.get("const").and_then(Json::as_str) {
        return vec![c.to_string()];
    }
    // An enum of unit variants only: every alternative is a value.
    let alternatives: Vec<&Json> = ["oneOf", "anyOf"]
        .iter()
        .filter_map(|k| node.get(*k).and_then(Json::as_array))
        .flatten()
        .collect();
    let values: Vec<Vec<String>> = alternatives
        .iter()
        .map(|alt| allowed_values(root, alt))
        .collect();
    if values.iter().any(Vec::is_empty) {
        return Vec::new();
    }
    values.concat()
}

/// Appends `doc` as `#` lines of at most [`WIDTH`] characters: paragraphs and `- ` list items
/// re-wrapped, rustdoc link definitions dropped, links reduced to their text.
fn comment(out: &mut String, doc: &str) {
    let mut blocks: Vec<String> = Vec::new();
    let mut current = String::new();
    for line in doc.lines().map(str::trim) {
        let is_link_def = line.starts_with('[') && line.contains("]: ");
        if line.is_empty() || is_link_def || line.starts_with("- ") {
            if !current.is_empty() {
                blocks.push(std::mem::take(&mut current));
            }
            if line.is_empty() || is_link_def {
                continue;
            }
        }
        if !current.is_empty() {
            current.push(' ');
        }
        current.push_str(line);
    }
    if !current.is_empty() {
        blocks.push(current);
    }
    for block in blocks {
        let mut line = String::from("#");
        for word in strip_links(&block).split_whitespace() {
            if line.len() > 1 && line.len() + 1 + word.len() > WIDTH {
                out.push_str(&line);
                out.push('\n');
                line = String::from("#");
            }
            line.push(' ');
            line.push_str(word);
        }
        out.push_str(&line);
        out.push('\n');
    }
}

/// `` [`X`] `` and `` [`X`](target) `` → `` `X` ``; `[text](target)` → `text`; other brackets
/// (ranges such as `[0, 1]`) are kept.
fn strip_links(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(open) = rest.find('[') {
        out.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        let Some(close) = after.find(']') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let inner = &after[..close];
        if inner.contains('[') {
            // An unclosed bracket (a half-open range such as `[0, 1)`): keep it.
            out.push('[');
            rest = after;
            continue;
        }
        let tail = &after[close + 1..];
        let target_end = tail
            .strip_prefix('(')
            .and_then(|t| t.find(')'))
            .map(|e| e + 2);
        let is_code = inner.len() >= 2 && inner.starts_with('`') && inner.ends_with('`');
        match target_end {
            Some(end) => {
                out.push_str(inner);
                rest = &tail[end..];
            }
            None if is_code => {
                out.push_str(inner);
                rest = tail;
            }
            None => {
                out.push('[');
                out.push_str(inner);
                out.push(']');
                rest = tail;
            }
        }
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_key_has_a_doc_comment() {
        let docs = key_docs().unwrap();
        assert!(docs.len() > 80, "{} keys", docs.len());
        for key in [
            "input.resize",
            "system.operator.eta",
            "ba.huber_px",
            "corr.radius",
        ] {
            assert!(docs.iter().any(|(k, _)| k == key), "{key} missing");
        }
        let missing: Vec<&str> = docs
            .iter()
            .filter(|(_, d)| d.as_deref().is_none_or(|d| d.trim().is_empty()))
            .map(|(k, _)| k.as_str())
            .collect();
        assert!(
            missing.is_empty(),
            "keys without a doc comment: {missing:?}"
        );
    }

    #[test]
    fn every_key_and_section_is_written_with_its_doc() {
        let text = SlamConfig::default().to_commented_toml().unwrap();
        for line in ["[input]", "[system]", "[system.operator]", "[ba]", "[corr]"] {
            assert!(text.lines().any(|l| l == line), "{line} missing:\n{text}");
        }
        // Unset optional settings appear commented out, set ones as values.
        assert!(text.contains("\n# max_frames = 1\n"), "{text}");
        assert!(text.contains("\nhuber_px = 0.1\n"), "{text}");
        // Every value line has a comment line above it.
        let lines: Vec<&str> = text.lines().collect();
        for (i, l) in lines.iter().enumerate() {
            if l.contains(" = ") && !l.starts_with('#') {
                assert!(lines[i - 1].starts_with('#'), "no doc above `{l}`");
            }
        }
    }

    #[test]
    fn links_reduce_to_their_code_span_and_ranges_stay() {
        assert_eq!(
            strip_links("Default [`DEFAULT_X`] (4), in `[0, 1]`; see [the docs](a/b.md)."),
            "Default `DEFAULT_X` (4), in `[0, 1]`; see the docs."
        );
        assert_eq!(strip_links("a [`X`](crate::x) b [c"), "a `X` b [c");
        assert_eq!(
            strip_links("in `[0, 1)`; see [`Y`]. [`Z`]"),
            "in `[0, 1)`; see `Y`. `Z`"
        );
    }

    #[test]
    fn floats_are_written_to_read_back_exactly() {
        assert_eq!(inline(&toml::Value::Float(f64::from(0.1f32)), true), "0.1");
        assert_eq!(inline(&toml::Value::Float(1e-10), false), "1e-10");
        assert_eq!(inline(&toml::Value::Float(2.0), false), "2.0");
        for x in [0.1f64, 1e-10, 2.0, 0.007843137718737125, 1.345] {
            let back: f64 = inline(&toml::Value::Float(x), false).parse().unwrap();
            assert_eq!(back, x);
        }
    }

    #[test]
    fn comments_wrap_and_keep_list_items() {
        let mut out = String::new();
        comment(
            &mut out,
            "First line\ncontinues.\n\n- item one\n- item two\n[`X`]: crate::x",
        );
        assert_eq!(out, "# First line continues.\n# - item one\n# - item two\n");
        let mut out = String::new();
        comment(&mut out, &"word ".repeat(40));
        assert!(out.lines().count() > 1);
        assert!(out.lines().all(|l| l.len() <= WIDTH && l.starts_with("# ")));
    }
}
