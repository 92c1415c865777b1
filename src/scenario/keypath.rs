//! Turning a TOML error's byte span into the dotted key path it belongs to.
//!
//! serde errors from the `toml` crate carry a span but not the path of the offending key. The
//! document is parsed once into toml's spanned tree; this module finds the deepest key (or array
//! element) whose key span or value span contains the error position, so an unknown key deep in
//! `[[model.blocks]]` is reported as `model.blocks[2].tua_s`. It also renders positions as
//! line/column for syntax errors.

use toml::de::{DeTable, DeValue};

/// Dotted key path of the deepest entry at byte `pos` ("" when none contains it).
pub fn key_path_at(root: &DeTable<'_>, pos: usize) -> String {
    let mut best: Vec<Seg> = Vec::new();
    let mut path: Vec<Seg> = Vec::new();
    walk_table(root, pos, &mut path, &mut best);
    render(&best)
}

/// Dotted path of the table whose value span is exactly `span` ("" for the document itself):
/// a "missing field" error points at the table that lacks the field.
pub fn table_path_with_span(root: &DeTable<'_>, span: &std::ops::Range<usize>) -> String {
    fn find(v: &DeValue<'_>, span: &std::ops::Range<usize>, path: &mut Vec<Seg>) -> bool {
        match v {
            DeValue::Table(t) => {
                for (k, v) in t.iter() {
                    path.push(Seg::Key(k.get_ref().to_string()));
                    if v.span() == *span || find(v.get_ref(), span, path) {
                        return true;
                    }
                    path.pop();
                }
                false
            }
            DeValue::Array(a) => {
                for (i, item) in a.iter().enumerate() {
                    path.push(Seg::Index(i));
                    if item.span() == *span || find(item.get_ref(), span, path) {
                        return true;
                    }
                    path.pop();
                }
                false
            }
            _ => false,
        }
    }
    let mut path = Vec::new();
    for (k, v) in root.iter() {
        path.push(Seg::Key(k.get_ref().to_string()));
        if v.span() == *span || find(v.get_ref(), span, &mut path) {
            return render(&path);
        }
        path.pop();
    }
    String::new()
}

/// One step of a key path.
#[derive(Debug, Clone)]
enum Seg {
    Key(String),
    Index(usize),
}

fn render(path: &[Seg]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            Seg::Key(k) => {
                if !s.is_empty() {
                    s.push('.');
                }
                if k.chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
                    && !k.is_empty()
                {
                    s.push_str(k);
                } else {
                    s.push_str(&format!("{k:?}"));
                }
            }
            Seg::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

fn contains(span: &std::ops::Range<usize>, pos: usize) -> bool {
    span.start <= pos && pos < span.end.max(span.start + 1)
}

fn consider(path: &[Seg], best: &mut Vec<Seg>) {
    if path.len() > best.len() {
        *best = path.to_vec();
    }
}

fn walk_table(t: &DeTable<'_>, pos: usize, path: &mut Vec<Seg>, best: &mut Vec<Seg>) {
    for (k, v) in t.iter() {
        path.push(Seg::Key(k.get_ref().to_string()));
        if contains(&k.span(), pos) || contains(&v.span(), pos) {
            consider(path, best);
        }
        // Descend regardless of the parent's span: the span of a table opened by a `[header]`
        // does not cover the keys below the header.
        walk_value(v.get_ref(), pos, path, best);
        path.pop();
    }
}

fn walk_value(v: &DeValue<'_>, pos: usize, path: &mut Vec<Seg>, best: &mut Vec<Seg>) {
    match v {
        DeValue::Table(t) => walk_table(t, pos, path, best),
        DeValue::Array(a) => {
            for (i, item) in a.iter().enumerate() {
                path.push(Seg::Index(i));
                if contains(&item.span(), pos) {
                    consider(path, best);
                }
                walk_value(item.get_ref(), pos, path, best);
                path.pop();
            }
        }
        _ => {}
    }
}

/// 1-based (line, column) of byte `pos` in `text` (column counted in characters).
pub fn line_col(text: &str, pos: usize) -> (usize, usize) {
    let pos = pos.min(text.len());
    let mut line = 1;
    let mut line_start = 0;
    for (i, c) in text.char_indices() {
        if i >= pos {
            break;
        }
        if c == '\n' {
            line += 1;
            line_start = i + 1;
        }
    }
    let col = text
        .get(line_start..pos)
        .map_or(pos - line_start, |s| s.chars().count())
        + 1;
    (line, col)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_nested_keys() {
        let text = "a = 1\n[time]\ndt_s = 1\n[[model.blocks]]\nname = \"x\"\n[[model.blocks]]\nname = \"y\"\ntau = 3\n";
        let root = DeTable::parse(text).unwrap();
        let pos = text.find("tau").unwrap();
        assert_eq!(key_path_at(root.get_ref(), pos), "model.blocks[1].tau");
        let pos = text.find("dt_s").unwrap();
        assert_eq!(key_path_at(root.get_ref(), pos), "time.dt_s");
        let inline = "m = { F = [[0, 1], [2, \"x\"]] }";
        let root = DeTable::parse(inline).unwrap();
        let pos = inline.find("\"x\"").unwrap();
        assert_eq!(key_path_at(root.get_ref(), pos), "m.F[1][1]");
    }

    #[test]
    fn line_and_column() {
        assert_eq!(line_col("ab\ncd", 4), (2, 2));
        assert_eq!(line_col("", 0), (1, 1));
    }
}
