//! Text files of whitespace-separated fields, one record a line (TUM
//! trajectories, ground-truth relations).
//!
//! Owns the one rule both formats share: blank lines and `#` comments are
//! skipped, and every other line must have the format's number of fields or
//! the error names its (1-based) line number. What the fields mean is the
//! caller's.

use anyhow::anyhow;

/// The data lines of `text` with their line numbers; each must have
/// `expected` fields (`layout` names them in the error, e.g. "t1 t2 x y z
/// roll pitch yaw").
pub fn records<'a>(
    text: &'a str,
    expected: usize,
    layout: &'a str,
) -> impl Iterator<Item = anyhow::Result<(usize, Vec<&'a str>)>> + 'a {
    text.lines().enumerate().filter_map(move |(i, line)| {
        let n = i + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            return None;
        }
        let tok: Vec<&str> = line.split_ascii_whitespace().collect();
        if tok.len() != expected {
            return Some(Err(anyhow!(
                "line {n}: expected {expected} fields ({layout}), found {}",
                tok.len()
            )));
        }
        Some(Ok((n, tok)))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn comments_and_blank_lines_are_skipped_and_a_short_line_is_named() {
        let text = "# header\n\n1 2 3\n  \n4 5\n";
        let got: Vec<_> = records(text, 3, "a b c").collect();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].as_ref().expect("ok"), &(3, vec!["1", "2", "3"]));
        let e = got[1].as_ref().expect_err("short").to_string();
        assert!(
            e.contains("line 5") && e.contains("a b c") && e.contains("found 2"),
            "{e}"
        );
    }
}
