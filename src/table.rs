//! The one table style of every command: a Markdown pipe table whose columns are padded to one
//! width, so it reads aligned in a terminal and pastes into Markdown (notes, issues, reports) as it
//! is. Headers carry their units (`median ms`, `success %`); numeric columns are right-aligned
//! (`---:`); legend lines under the table explain abbreviated headers.
//!
//! Commands that print a table also take `--json`, which writes the same rows as records.

use std::fmt;

/// A table: headers, rows of cells (text, already formatted), legend lines.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Table {
    headers: Vec<String>,
    rows: Vec<Vec<String>>,
    legend: Vec<String>,
}

impl Table {
    /// A table with these column headers (units in them).
    pub fn new<S: Into<String>>(headers: impl IntoIterator<Item = S>) -> Table {
        Table { headers: headers.into_iter().map(Into::into).collect(), ..Default::default() }
    }

    /// Appends a row; missing cells read `-`, cells past the headers are dropped.
    pub fn row<S: Into<String>>(&mut self, cells: impl IntoIterator<Item = S>) -> &mut Table {
        let mut cells: Vec<String> = cells.into_iter().map(Into::into).collect();
        cells.resize(self.headers.len(), "-".into());
        self.rows.push(cells);
        self
    }

    /// Appends a legend line, printed under the table.
    pub fn legend(&mut self, line: impl Into<String>) -> &mut Table {
        self.legend.push(line.into());
        self
    }

    /// Rows so far.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

/// Whether `cell` reads as a number (`12`, `-3.5`, `+7`, `4/5`, `1.23 k`, `**81.0**`); `-`
/// (no value) fits any column.
fn numeric(cell: &str) -> bool {
    let bare = cell.trim().trim_matches('*');
    let first = bare.split([' ', '/']).next().unwrap_or("");
    bare == "-" || first.trim_start_matches(['+', '−']).parse::<f64>().is_ok_and(f64::is_finite)
}

impl fmt::Display for Table {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let width = |s: &str| s.chars().count();
        let columns = self.headers.len();
        let mut widths: Vec<usize> = self.headers.iter().map(|h| width(h).max(3)).collect();
        for row in &self.rows {
            for (w, cell) in widths.iter_mut().zip(row) {
                *w = (*w).max(width(cell));
            }
        }
        let right: Vec<bool> = (0..columns)
            .map(|c| {
                !self.rows.is_empty()
                    && self.rows.iter().all(|r| numeric(&r[c]))
                    && self.rows.iter().any(|r| r[c] != "-")
            })
            .collect();
        let line = |f: &mut fmt::Formatter<'_>, cells: &[String]| -> fmt::Result {
            write!(f, "|")?;
            for (c, cell) in cells.iter().enumerate() {
                let pad = " ".repeat(widths[c] - width(cell));
                if right[c] { write!(f, " {pad}{cell} |")? } else { write!(f, " {cell}{pad} |")? }
            }
            writeln!(f)
        };
        line(f, &self.headers)?;
        write!(f, "|")?;
        for c in 0..columns {
            let dashes = "-".repeat(widths[c] - usize::from(right[c]));
            write!(f, " {dashes}{} |", if right[c] { ":" } else { "" })?;
        }
        writeln!(f)?;
        for row in &self.rows {
            line(f, row)?;
        }
        for legend in &self.legend {
            writeln!(f, "{legend}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_line_up_numbers_go_right_and_the_legend_follows() {
        let mut table = Table::new(["object", "trials", "success %", "label"]);
        table.row(["mug", "12", "91.7", "11/12"]).row(["mustard bottle", "4", "-", "0/4"]).row(["x"]);
        table.legend("success %: trials held");
        let text = table.to_string();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "| object         | trials | success % | label |");
        assert_eq!(lines[1], "| -------------- | -----: | --------: | ----: |");
        assert_eq!(lines[2], "| mug            |     12 |      91.7 | 11/12 |");
        assert_eq!(lines[3], "| mustard bottle |      4 |         - |   0/4 |");
        assert_eq!(lines[4], "| x              |      - |         - |     - |");
        assert_eq!(lines[5], "success %: trials held");
        assert!(lines[..5].iter().all(|l| l.chars().count() == lines[0].chars().count()), "{text}");
    }

    #[test]
    fn what_counts_as_a_number() {
        for yes in ["12", "-3.5", "+7", "4/5", "1.23 k", "**81.0**", "-", "−2"] {
            assert!(numeric(yes), "{yes}");
        }
        for no in ["mug", "yes", "NaN", "inf", "cpu (sw)", ""] {
            assert!(!numeric(no), "{no}");
        }
    }
}
