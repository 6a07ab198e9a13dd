//! Reads the list of points after a trajectory field, in every form COT_FORMAT.md accepts:
//! `[(x, y), …]` (signs, spaces and a trailing comma optional), OmniDrive's `[PT, (x, y), …]`,
//! NAVSIM's `(x, y, heading)`, JSON `[[x, y], …]` and `[{"x": …, "y": …}, …]`, and a bare
//! `(x, y), (x, y)` without the outer brackets. One scanner handles all of them, so JSON that a model
//! wrote with `+` signs (not JSON) still reads.

/// Why a list could not be read.
#[derive(Debug, Clone, PartialEq)]
pub enum ListError {
    /// No `[` or `(` where the list should start.
    NoList,
    /// The list was never closed (the output was cut off), after `items` items.
    Unclosed { items: usize },
    /// The list holds no points.
    Empty,
    /// Some points could not be read; one message per bad point.
    Unreadable { bad: Vec<String>, total: usize },
}

impl std::fmt::Display for ListError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ListError::NoList => f.write_str("the trajectory field holds no list of points"),
            ListError::Unclosed { items } => write!(
                f,
                "the trajectory list is not closed (output cut off after {items} item(s)?)"
            ),
            ListError::Empty => f.write_str("the trajectory list is empty"),
            ListError::Unreadable { bad, total } => {
                write!(
                    f,
                    "{} of {total} waypoints unreadable: {}",
                    bad.len(),
                    bad.join("; ")
                )
            }
        }
    }
}

/// Whether `text` (one or more lines) closes every bracket it opens; used to decide how many lines a
/// list spans.
pub fn brackets_balanced(text: &str) -> bool {
    let mut depth = 0i64;
    for c in text.chars() {
        match c {
            '[' | '(' | '{' => depth += 1,
            ']' | ')' | '}' => depth -= 1,
            _ => {}
        }
    }
    depth <= 0
}

/// Whether `text` starts a list (after whitespace).
pub fn starts_list(text: &str) -> bool {
    matches!(text.trim_start().chars().next(), Some('[' | '(' | '{'))
}

/// Reads the points of the first list in `text`, as (x, y) in the frame they were written in.
pub fn parse_points(text: &str) -> Result<Vec<(f64, f64)>, ListError> {
    let start = text
        .find('[')
        .or_else(|| text.find('('))
        .ok_or(ListError::NoList)?;
    let rest = &text[start..];
    let body = if let Some(inner) = rest.strip_prefix('[') {
        match closing(rest) {
            Some(end) => &rest[1..end],
            None => {
                return Err(ListError::Unclosed {
                    items: split_top(inner).len(),
                })
            }
        }
    } else {
        // Bare `(x, y), (x, y)`: the items run to the end of the text.
        if !brackets_balanced(rest) {
            return Err(ListError::Unclosed {
                items: split_top(rest).len(),
            });
        }
        rest
    };
    let items: Vec<&str> = split_top(body)
        .into_iter()
        .map(str::trim)
        .filter(|item| !item.is_empty() && !is_marker(item))
        .collect();
    if items.is_empty() {
        return Err(ListError::Empty);
    }
    let mut points = Vec::with_capacity(items.len());
    let mut bad = Vec::new();
    for (i, item) in items.iter().enumerate() {
        match parse_item(item) {
            Ok(p) => points.push(p),
            Err(why) => bad.push(format!("point {} `{}`: {why}", i + 1, shorten(item))),
        }
    }
    if bad.is_empty() {
        Ok(points)
    } else {
        Err(ListError::Unreadable {
            bad,
            total: items.len(),
        })
    }
}

/// Byte index of the bracket closing the one `s` starts with.
fn closing(s: &str) -> Option<usize> {
    let mut depth = 0i64;
    for (i, c) in s.char_indices() {
        match c {
            '[' | '(' | '{' => depth += 1,
            ']' | ')' | '}' => {
                depth -= 1;
                if depth == 0 {
                    return Some(i);
                }
            }
            _ => {}
        }
    }
    None
}

/// Splits on commas outside any bracket.
fn split_top(s: &str) -> Vec<&str> {
    let mut parts = Vec::new();
    let mut depth = 0i64;
    let mut from = 0;
    for (i, c) in s.char_indices() {
        match c {
            '[' | '(' | '{' => depth += 1,
            ']' | ')' | '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(&s[from..i]);
                from = i + 1;
            }
            _ => {}
        }
    }
    parts.push(&s[from..]);
    parts
}

/// A bare word such as OmniDrive's `PT` marker: no digits, no brackets.
fn is_marker(item: &str) -> bool {
    item.chars()
        .all(|c| c.is_ascii_alphabetic() || c == '_' || c == '<' || c == '>')
}

fn parse_item(item: &str) -> Result<(f64, f64), String> {
    let open = item.chars().next().unwrap_or(' ');
    let close = match open {
        '(' => ')',
        '[' => ']',
        '{' => '}',
        _ => return Err("not a bracketed point".into()),
    };
    let inner = item
        .strip_prefix(open)
        .and_then(|s| s.strip_suffix(close))
        .ok_or_else(|| "brackets do not match".to_string())?;
    if open == '{' {
        return parse_object(inner);
    }
    let values: Vec<&str> = inner.split(',').map(str::trim).collect();
    // (x, y) or NAVSIM's (x, y, heading): the heading is not part of a waypoint.
    if values.len() != 2 && values.len() != 3 {
        return Err(format!(
            "{} values (expected x, y or x, y, heading)",
            values.len()
        ));
    }
    Ok((parse_number(values[0])?, parse_number(values[1])?))
}

fn parse_object(inner: &str) -> Result<(f64, f64), String> {
    let (mut x, mut y) = (None, None);
    for field in split_top(inner) {
        let Some((key, value)) = field.split_once(':') else {
            return Err(format!("`{}` is not a key: value pair", field.trim()));
        };
        match key.trim().trim_matches(['"', '\'']) {
            "x" => x = Some(parse_number(value.trim())?),
            "y" => y = Some(parse_number(value.trim())?),
            _ => {}
        }
    }
    match (x, y) {
        (Some(x), Some(y)) => Ok((x, y)),
        _ => Err("no \"x\" and \"y\" keys".into()),
    }
}

/// A finite decimal number, optionally signed (`+2.14`), optionally with a metre unit (`2.1m`).
pub fn parse_number(s: &str) -> Result<f64, String> {
    let s = s.trim();
    let s = s.strip_suffix('m').map(str::trim_end).unwrap_or(s);
    let digits = match s.strip_prefix('+') {
        Some(rest) if rest.starts_with(|c: char| c.is_ascii_digit() || c == '.') => rest,
        _ => s,
    };
    let looks_numeric = digits
        .chars()
        .all(|c| c.is_ascii_digit() || matches!(c, '.' | '-' | 'e' | 'E' | '+'));
    match digits.parse::<f64>() {
        Ok(v) if looks_numeric && v.is_finite() => Ok(v),
        _ => Err(format!("`{}` is not a number", shorten(s))),
    }
}

fn shorten(s: &str) -> String {
    const MAX: usize = 40;
    if s.chars().count() <= MAX {
        s.to_string()
    } else {
        format!("{}…", s.chars().take(MAX).collect::<String>())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_every_listed_form() {
        let expected = vec![(1.0, -0.5), (2.25, 0.0)];
        for text in [
            "[(+1.00, -0.50), (+2.25, +0.00)]",
            "[(1,-0.5),(2.25,0)]",
            "[ ( 1.0 , -0.5 ) , ( 2.25 , 0.0 ) , ]",
            "[PT, (+1.00, -0.50), (+2.25, 0.0)]",
            "[PT, (+1.00, -0.50, 0.01), (+2.25, 0.0, -0.02)]",
            "[[1.0, -0.5], [2.25, 0.0]]",
            "[[+1.0, -0.5], [+2.25, 0.0]]",
            r#"[{"x": 1.0, "y": -0.5}, {"y": 0.0, "x": 2.25}]"#,
            "(1.0, -0.5), (2.25, 0.0)",
            "[(1.0m, -0.5m), (2.25m, 0m)]",
        ] {
            assert_eq!(parse_points(text), Ok(expected.clone()), "{text}");
        }
    }

    #[test]
    fn reports_what_it_cannot_read() {
        assert_eq!(parse_points("none"), Err(ListError::NoList));
        assert_eq!(parse_points("[]"), Err(ListError::Empty));
        assert_eq!(
            parse_points("[(1, 2), (3, 4"),
            Err(ListError::Unclosed { items: 2 })
        );
        let Err(ListError::Unreadable { bad, total }) =
            parse_points("[(1, 2), (x, 4), (5), (nan, 1), (inf, 2), (1, 2)]")
        else {
            panic!("expected unreadable points");
        };
        assert_eq!(total, 6);
        assert_eq!(bad.len(), 4);
        assert!(bad[0].starts_with("point 2"), "{bad:?}");
    }

    #[test]
    fn numbers() {
        assert_eq!(parse_number("+2.14"), Ok(2.14));
        assert_eq!(parse_number("-0.03"), Ok(-0.03));
        assert_eq!(parse_number(".5"), Ok(0.5));
        assert_eq!(parse_number("1e-2"), Ok(0.01));
        assert!(parse_number("+-1").is_err());
        assert!(parse_number("NaN").is_err());
        assert!(parse_number("").is_err());
    }
}
