//! Profiles (`docs/scenario-format.md` §3.4): a number, a `[profiles]` name or a table of kind
//! `constant`, `sinusoid`, `table` or `csv`, each turned into a checked [`Profile`]; the
//! `[profiles]` table itself; and the CSV files a `csv` profile reads.
//!
//! A CSV file is read through the caller's resolver once, by the name as written, and kept as an
//! attachment so a log can carry it. This module does not know where a profile is used (an
//! F entry, a gain, an input): callers pass the key path.

use std::collections::BTreeMap;

use super::check::{err, finite, one_of, only_keys, positive};
use super::context::Ctx;
use crate::error::InputError;
use crate::model::Profile;
use crate::scenario::raw::{ProfileSpec, RawProfile};

/// Builds the `[profiles]` table into `cx.profiles`, in name order. A named profile must be
/// defined in place, not refer to another name.
pub(super) fn named(
    cx: &mut Ctx<'_>,
    profiles: Option<&BTreeMap<String, ProfileSpec>>,
) -> Result<(), InputError> {
    for (pname, spec) in profiles.into_iter().flatten() {
        let key = format!("profiles.{pname}");
        if let ProfileSpec::Named(other) = spec {
            return Err(err(
                key,
                format!("a named profile must be defined here, not refer to another ({other:?})"),
            ));
        }
        let p = cx.profile(&key, spec)?;
        cx.profiles.insert(pname.clone(), p);
    }
    Ok(())
}

impl Ctx<'_> {
    /// The profile written at `key`: a constant, a `[profiles]` entry, or a table.
    pub(super) fn profile(&mut self, key: &str, spec: &ProfileSpec) -> Result<Profile, InputError> {
        match spec {
            ProfileSpec::Number(v) => Ok(Profile::Constant(finite(key, *v)?)),
            ProfileSpec::Named(name) => self.named_profile(key, name),
            ProfileSpec::Table(t) => self.profile_table(key, t),
        }
    }

    /// A `[profiles]` entry by name.
    fn named_profile(&self, key: &str, name: &str) -> Result<Profile, InputError> {
        self.profiles.get(name).cloned().ok_or_else(|| {
            let known: Vec<&str> = self.profiles.keys().map(String::as_str).collect();
            err(
                key,
                if known.is_empty() {
                    format!("no profile named {name:?}: there is no [profiles] table")
                } else {
                    format!(
                        "no profile named {name:?} in [profiles] (defined: {})",
                        known.join(", ")
                    )
                },
            )
        })
    }

    /// A profile table, by its `kind`, checked by [`Profile::validate`] under `key`.
    fn profile_table(&mut self, key: &str, t: &RawProfile) -> Result<Profile, InputError> {
        let p = match t.kind.as_str() {
            "constant" => constant(key, t)?,
            "sinusoid" => sinusoid(key, t)?,
            "table" => table(key, t)?,
            "csv" => self.csv_profile(key, t)?,
            other => {
                return Err(err(
                    format!("{key}.kind"),
                    format!(
                        "unknown profile kind {other:?}: expected \"constant\", \"sinusoid\", \"table\" or \"csv\""
                    ),
                ));
            }
        };
        p.validate().map_err(|e| e.under(key))?;
        Ok(p)
    }

    /// `kind = "csv"`: a table read from `file` — its second column, or the column named
    /// `column` of a multi-column file whose first column is `t_s`.
    fn csv_profile(&mut self, key: &str, t: &RawProfile) -> Result<Profile, InputError> {
        only_keys(key, "csv", &t.given_keys(), &["file", "column"])?;
        let fkey = format!("{key}.file");
        let file = t
            .file
            .as_deref()
            .ok_or_else(|| err(&fkey, "missing: a csv profile needs `file`"))?;
        let Some(column) = &t.column else {
            let bytes = self.file_bytes(&fkey, file)?;
            let (t_s, value) = parse_csv(file.trim(), &bytes).map_err(|e| err(&fkey, e))?;
            return Ok(Profile::Table { t_s, value });
        };
        let name = file.trim().to_string();
        let table = match self.tables.get(&name) {
            Some(t) => t.clone(),
            None => {
                let bytes = self.file_bytes(&fkey, file)?;
                let parsed =
                    std::sync::Arc::new(CsvTable::parse(&name, &bytes).map_err(|e| err(&fkey, e))?);
                self.tables.insert(name.clone(), parsed.clone());
                parsed
            }
        };
        let value = table.column(column).ok_or_else(|| {
            err(
                format!("{key}.column"),
                format!(
                    "{name} has no column {column:?} (its columns: {})",
                    table.names[1..].join(", ")
                ),
            )
        })?;
        Ok(Profile::Table {
            t_s: table.t_s.clone(),
            value: value.to_vec(),
        })
    }

    /// The bytes of a referenced file, read once through the resolver and kept as an attachment
    /// under the name as written.
    pub(super) fn file_bytes(&mut self, key: &str, file: &str) -> Result<Vec<u8>, InputError> {
        let f = file.trim();
        if f.is_empty() || f.starts_with('/') || f.starts_with('\\') || f.contains(':') {
            return Err(err(
                key,
                format!("{file:?} must be a path relative to the scenario file"),
            ));
        }
        Ok(match self.attachments.iter().find(|(n, _)| n == f) {
            Some((_, b)) => b.clone(),
            None => {
                let b = (self.resolve)(f).map_err(|e| err(key, e))?;
                self.attachments.push((f.to_string(), b.clone()));
                b
            }
        })
    }
}

/// A multi-column CSV of time series (a trajectory file): a header naming the columns, the first
/// of which is `t_s` (seconds, strictly increasing), then rows of finite numbers, one per
/// column. Blank lines and lines starting with `#` are skipped; a UTF-8 byte-order mark is
/// allowed. A column drives a profile by linear interpolation between rows (held at the first
/// and last values outside the file's time span), like a `table`.
#[derive(Debug, Clone, PartialEq)]
pub struct CsvTable {
    /// The header, `t_s` first.
    pub names: Vec<String>,
    /// The times.
    pub t_s: Vec<f64>,
    /// The other columns, in header order.
    pub columns: Vec<Vec<f64>>,
}

impl CsvTable {
    /// Parses `bytes` of the file `name`. Errors name the file, the line and the column.
    pub fn parse(name: &str, bytes: &[u8]) -> Result<CsvTable, String> {
        let text = std::str::from_utf8(bytes).map_err(|_| format!("{name} is not UTF-8 text"))?;
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let mut names: Option<Vec<String>> = None;
        let (mut t_s, mut columns): (Vec<f64>, Vec<Vec<f64>>) = (Vec::new(), Vec::new());
        for (i, raw_line) in text.lines().enumerate() {
            let line = raw_line.trim();
            let ln = i + 1;
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let Some(header) = &names else {
                if fields.first() != Some(&"t_s") {
                    return Err(format!(
                        "{name} line {ln}: the header's first column must be `t_s`, got {:?}",
                        fields.first().copied().unwrap_or("")
                    ));
                }
                if fields.len() < 2 {
                    return Err(format!("{name} line {ln}: the header names no data column"));
                }
                for (c, f) in fields.iter().enumerate() {
                    if f.is_empty() {
                        return Err(format!("{name} line {ln}: column {} has no name", c + 1));
                    }
                    if fields[..c].contains(f) {
                        return Err(format!("{name} line {ln}: column {f:?} is named twice"));
                    }
                }
                columns = vec![Vec::new(); fields.len() - 1];
                names = Some(fields.iter().map(|f| f.to_string()).collect());
                continue;
            };
            if fields.len() != header.len() {
                return Err(format!(
                    "{name} line {ln}: {} columns, the header has {} ({})",
                    fields.len(),
                    header.len(),
                    header.join(",")
                ));
            }
            for (c, f) in fields.iter().enumerate() {
                let v = f
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        if f.is_empty() {
                            format!(
                                "{name} line {ln}, column {}: the value is missing",
                                header[c]
                            )
                        } else {
                            format!(
                                "{name} line {ln}, column {}: {f:?} is not a finite number",
                                header[c]
                            )
                        }
                    })?;
                if c == 0 {
                    if let Some(&last) = t_s.last()
                        && v <= last
                    {
                        return Err(format!(
                            "{name} line {ln}, column t_s: times must be strictly increasing, got {v} after {last}"
                        ));
                    }
                    t_s.push(v);
                } else {
                    columns[c - 1].push(v);
                }
            }
        }
        let names = names.ok_or_else(|| format!("{name}: no header line"))?;
        if t_s.is_empty() {
            return Err(format!("{name}: no data rows after the header"));
        }
        Ok(CsvTable {
            names,
            t_s,
            columns,
        })
    }

    /// The values of the column named `column` (not `t_s`).
    pub fn column(&self, column: &str) -> Option<&[f64]> {
        self.names[1..]
            .iter()
            .position(|n| n == column)
            .map(|c| self.columns[c].as_slice())
    }
}

/// `kind = "constant"`: `value`.
fn constant(key: &str, t: &RawProfile) -> Result<Profile, InputError> {
    only_keys(key, "constant", &t.given_keys(), &["value"])?;
    let v = t.value.ok_or_else(|| {
        err(
            format!("{key}.value"),
            "missing: a constant profile needs `value`",
        )
    })?;
    Ok(Profile::Constant(finite(&format!("{key}.value"), v)?))
}

/// `kind = "sinusoid"`: `amplitude`, `frequency_hz` or `period_s`, `phase_rad`, `offset`.
fn sinusoid(key: &str, t: &RawProfile) -> Result<Profile, InputError> {
    only_keys(
        key,
        "sinusoid",
        &t.given_keys(),
        &[
            "amplitude",
            "frequency_hz",
            "period_s",
            "phase_rad",
            "offset",
        ],
    )?;
    let amplitude = t.amplitude.ok_or_else(|| {
        err(
            format!("{key}.amplitude"),
            "missing: a sinusoid needs `amplitude`",
        )
    })?;
    finite(&format!("{key}.amplitude"), amplitude)?;
    let frequency_hz = sinusoid_frequency(key, t)?;
    Ok(Profile::Sinusoid {
        amplitude,
        frequency_hz,
        phase_rad: finite(&format!("{key}.phase_rad"), t.phase_rad.unwrap_or(0.0))?,
        offset: finite(&format!("{key}.offset"), t.offset.unwrap_or(0.0))?,
    })
}

/// A sinusoid's frequency (Hz), from exactly one of `frequency_hz` (> 0) and `period_s` (> 0);
/// a constant is `kind = "constant"`.
fn sinusoid_frequency(key: &str, t: &RawProfile) -> Result<f64, InputError> {
    match one_of(
        key,
        &[
            ("frequency_hz", t.frequency_hz.is_some()),
            ("period_s", t.period_s.is_some()),
        ],
    )? {
        Some(0) => positive(
            &format!("{key}.frequency_hz"),
            t.frequency_hz.unwrap_or(0.0),
        ),
        Some(_) => Ok(1.0 / positive(&format!("{key}.period_s"), t.period_s.unwrap_or(0.0))?),
        None => Err(err(
            format!("{key}.frequency_hz"),
            "missing: a sinusoid needs `frequency_hz` or `period_s`",
        )),
    }
}

/// `kind = "table"`: `t_s` and `values` of the same length, finite values.
fn table(key: &str, t: &RawProfile) -> Result<Profile, InputError> {
    only_keys(key, "table", &t.given_keys(), &["t_s", "values"])?;
    let t_s = t.t_s.clone().ok_or_else(|| {
        err(
            format!("{key}.t_s"),
            "missing: a table profile needs `t_s` and `values`",
        )
    })?;
    let values = t.values.clone().ok_or_else(|| {
        err(
            format!("{key}.values"),
            "missing: a table profile needs `t_s` and `values`",
        )
    })?;
    if values.len() != t_s.len() {
        return Err(err(
            format!("{key}.values"),
            format!("has {} entries but t_s has {}", values.len(), t_s.len()),
        ));
    }
    for (i, v) in values.iter().enumerate() {
        finite(&format!("{key}.values[{i}]"), *v)?;
    }
    Ok(Profile::Table { t_s, value: values })
}

/// Parses a two-column CSV: a header line (e.g. `t_s,value`), then `t,value` rows with strictly
/// increasing t. Blank lines and lines starting with `#` are skipped.
pub fn parse_csv(name: &str, bytes: &[u8]) -> Result<(Vec<f64>, Vec<f64>), String> {
    let text = std::str::from_utf8(bytes).map_err(|_| format!("{name} is not UTF-8 text"))?;
    let mut header_seen = false;
    let (mut t_s, mut values) = (Vec::new(), Vec::new());
    for (i, raw_line) in text.lines().enumerate() {
        let line = raw_line.trim();
        let ln = i + 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != 2 {
            return Err(format!(
                "{name} line {ln}: expected 2 comma-separated columns (t_s,value), got {}",
                fields.len()
            ));
        }
        if !header_seen {
            header_seen = true;
            if fields.iter().all(|f| f.parse::<f64>().is_ok()) {
                return Err(format!(
                    "{name} line {ln}: the first line must be a header such as `t_s,value`"
                ));
            }
            continue;
        }
        let [t, v] = csv_row(name, ln, &fields)?;
        if let Some(&last) = t_s.last()
            && t <= last
        {
            return Err(format!(
                "{name} line {ln}: times must be strictly increasing, got {t} after {last}"
            ));
        }
        t_s.push(t);
        values.push(v);
    }
    if t_s.is_empty() {
        return Err(format!("{name}: no data rows after the header"));
    }
    Ok((t_s, values))
}

/// The two finite numbers of data line `ln` of CSV `name`.
fn csv_row(name: &str, ln: usize, fields: &[&str]) -> Result<[f64; 2], String> {
    let mut nums = [0.0; 2];
    for (k, f) in fields.iter().enumerate() {
        nums[k] = f
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{name} line {ln}: {f:?} is not a finite number"))?;
    }
    Ok(nums)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_parsing() {
        let (t, v) = parse_csv("a.csv", b"t_s,value\n0,1\n# c\n\n1.5, 2\r\n").unwrap();
        assert_eq!(t, [0.0, 1.5]);
        assert_eq!(v, [1.0, 2.0]);
        for (bad, what) in [
            (&b"0,1\n1,2\n"[..], "header"),
            (b"t,v\n0,1\n0,2\n", "increasing"),
            (b"t,v\n0,1,3\n", "2 comma"),
            (b"t,v\n0,x\n", "finite"),
            (b"t,v\n0,nan\n", "finite"),
            (b"t,v\n", "no data"),
            (b"\xff\xfe", "UTF-8"),
        ] {
            let e = parse_csv("a.csv", bad).unwrap_err();
            assert!(e.contains(what), "{e}");
        }
    }
}
