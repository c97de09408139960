//! `--set key.path=value` overrides, applied to the parsed TOML document before
//! it is turned into the typed schema, so overridden values go through exactly
//! the same checks as values written in the file.

use toml::{Table, Value};

/// One `--set` argument, parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// The argument as the user wrote it, for error messages.
    pub raw: String,
    /// Dotted path with indices, e.g. `agents[1].lidar.beams`.
    pub path: String,
    segments: Vec<Segment>,
    value: Value,
}

#[derive(Debug, Clone, PartialEq)]
enum Segment {
    Key(String),
    Index(usize),
}

impl Override {
    /// Parses `key.path=value`. The value is read as a TOML value (`3`, `0.5`,
    /// `true`, `[1, 2]`, `"text"`); anything that is not valid TOML is taken as
    /// a bare string, so `world.layout=grid_town` works without quotes.
    pub fn parse(raw: &str) -> Result<Override, String> {
        let (path, value_text) = raw
            .split_once('=')
            .ok_or_else(|| "expected key.path=value".to_string())?;
        let path = path.trim();
        let segments = parse_path(path)?;
        let value_text = value_text.trim();
        if value_text.is_empty() {
            return Err(format!("{path}: missing value after '='"));
        }
        let value = match format!("v = {value_text}").parse::<Table>() {
            Ok(mut t) => t.remove("v").unwrap_or(Value::String(value_text.into())),
            Err(_) => Value::String(value_text.to_string()),
        };
        Ok(Override {
            raw: raw.to_string(),
            path: path.to_string(),
            segments,
            value,
        })
    }

    /// Writes the value into `doc`, creating missing tables on the way. Indices
    /// must address existing array elements.
    pub fn apply(&self, doc: &mut Table) -> Result<(), String> {
        let mut current: &mut Value = {
            let Segment::Key(first) = &self.segments[0] else {
                return Err(format!("{}: must start with a key", self.path));
            };
            if self.segments.len() == 1 {
                doc.insert(first.clone(), self.value.clone());
                return Ok(());
            }
            doc.entry(first.clone()).or_insert_with(|| Value::Table(Table::new()))
        };
        let mut walked = match &self.segments[0] {
            Segment::Key(k) => k.clone(),
            Segment::Index(_) => unreachable!("checked above"),
        };
        for (i, seg) in self.segments.iter().enumerate().skip(1) {
            let last = i + 1 == self.segments.len();
            match seg {
                Segment::Key(key) => {
                    let table = current
                        .as_table_mut()
                        .ok_or_else(|| format!("{walked}: is not a table, cannot set .{key}"))?;
                    if last {
                        table.insert(key.clone(), self.value.clone());
                        return Ok(());
                    }
                    current = table.entry(key.clone()).or_insert_with(|| Value::Table(Table::new()));
                    walked = format!("{walked}.{key}");
                }
                Segment::Index(idx) => {
                    let array = current
                        .as_array_mut()
                        .ok_or_else(|| format!("{walked}: is not an array, cannot index [{idx}]"))?;
                    let len = array.len();
                    let slot = array
                        .get_mut(*idx)
                        .ok_or_else(|| format!("{walked}[{idx}]: index out of range ({walked} has {len} entries)"))?;
                    if last {
                        *slot = self.value.clone();
                        return Ok(());
                    }
                    current = slot;
                    walked = format!("{walked}[{idx}]");
                }
            }
        }
        Ok(())
    }
}

fn parse_path(path: &str) -> Result<Vec<Segment>, String> {
    let bad = |why: &str| format!("{path}: bad key path ({why}); expected e.g. world.seed or agents[1].lidar.beams");
    if path.is_empty() {
        return Err(bad("empty"));
    }
    let mut segments = Vec::new();
    for part in path.split('.') {
        let (key, mut rest) = match part.find('[') {
            Some(p) => (&part[..p], &part[p..]),
            None => (part, ""),
        };
        if key.is_empty() || !key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
            return Err(bad("each part must be a key name"));
        }
        segments.push(Segment::Key(key.to_string()));
        while !rest.is_empty() {
            let close = rest.find(']').ok_or_else(|| bad("unclosed '['"))?;
            if !rest.starts_with('[') {
                return Err(bad("text after ']'"));
            }
            let idx: usize = rest[1..close]
                .parse()
                .map_err(|_| bad("index must be a non-negative integer"))?;
            segments.push(Segment::Index(idx));
            rest = &rest[close + 1..];
        }
    }
    Ok(segments)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn doc() -> Table {
        r#"
            [world]
            seed = 1
            [[agents]]
            name = "a"
            [[agents]]
            name = "b"
            [agents.lidar]
            beams = 32
        "#
        .parse()
        .unwrap()
    }

    #[test]
    fn sets_nested_and_indexed_values() {
        let mut d = doc();
        Override::parse("world.seed=42").unwrap().apply(&mut d).unwrap();
        Override::parse("agents[1].lidar.beams=64")
            .unwrap()
            .apply(&mut d)
            .unwrap();
        Override::parse("world.layout=grid_town")
            .unwrap()
            .apply(&mut d)
            .unwrap();
        assert_eq!(d["world"]["seed"].as_integer(), Some(42));
        assert_eq!(d["agents"][1]["lidar"]["beams"].as_integer(), Some(64));
        assert_eq!(d["world"]["layout"].as_str(), Some("grid_town"));
    }

    #[test]
    fn rejects_malformed_arguments() {
        assert_eq!(Override::parse("world.seed").unwrap_err(), "expected key.path=value");
        assert!(Override::parse("world..seed=1").unwrap_err().contains("bad key path"));
        assert!(Override::parse("agents[x].name=1").unwrap_err().contains("index"));
        assert!(Override::parse("world.seed=").unwrap_err().contains("missing value"));
        let mut d = doc();
        let err = Override::parse("agents[5].name=c").unwrap().apply(&mut d).unwrap_err();
        assert_eq!(err, "agents[5]: index out of range (agents has 2 entries)");
        let err = Override::parse("world.seed.x=1").unwrap().apply(&mut d).unwrap_err();
        assert_eq!(err, "world.seed: is not a table, cannot set .x");
    }
}
