//! Reading and writing the shared CSV files (columns in `protocols/csv-formats.md`).
//!
//! Every error names the file, the line and the column, so a user can fix the input without
//! guessing. Numbers must be finite: `NaN` or `inf` in an input file is an error, not a value.
//! The files are plain comma-separated text without quoting (all columns are numbers or ids).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// A CSV input that cannot be used.
#[derive(Debug, Error)]
pub enum CsvError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: the file is empty (expected a header line)")]
    Empty { path: PathBuf },
    #[error("{path}: the header has no column `{column}` (it has: {found})")]
    MissingColumn {
        path: PathBuf,
        column: String,
        found: String,
    },
    #[error("{path}:{line}: column `{column}` holds `{value}`, which is not a finite number")]
    NotANumber {
        path: PathBuf,
        line: usize,
        column: String,
        value: String,
    },
    #[error("{path}:{line}: {found} fields, the header has {expected}")]
    FieldCount {
        path: PathBuf,
        line: usize,
        found: usize,
        expected: usize,
    },
    #[error("{path}: no data rows after the header")]
    NoRows { path: PathBuf },
    #[error("{path}:{line}: {message}")]
    Invalid {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// A parsed CSV file: the header and the data rows with their line numbers.
#[derive(Debug, Clone)]
pub struct CsvTable {
    path: PathBuf,
    header: Vec<String>,
    rows: Vec<(usize, Vec<String>)>,
}

impl CsvTable {
    /// Read and split a file; blank lines are skipped.
    pub fn read(path: &Path) -> Result<Self, CsvError> {
        let text = std::fs::read_to_string(path).map_err(|source| CsvError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(path, &text)
    }

    /// Split CSV text; `path` is only used in error messages.
    pub fn parse(path: &Path, text: &str) -> Result<Self, CsvError> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
            .filter(|(_, l)| !l.trim().is_empty());
        let (_, header_line) = lines.next().ok_or_else(|| CsvError::Empty {
            path: path.to_path_buf(),
        })?;
        let header: Vec<String> = header_line
            .trim_start_matches('\u{feff}')
            .split(',')
            .map(|h| h.trim().to_string())
            .collect();
        let mut rows = Vec::new();
        for (line, text) in lines {
            let fields: Vec<String> = text.split(',').map(|f| f.trim().to_string()).collect();
            if fields.len() != header.len() {
                return Err(CsvError::FieldCount {
                    path: path.to_path_buf(),
                    line,
                    found: fields.len(),
                    expected: header.len(),
                });
            }
            rows.push((line, fields));
        }
        Ok(Self {
            path: path.to_path_buf(),
            header,
            rows,
        })
    }

    /// The file this table came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Column names in file order.
    pub fn header(&self) -> &[String] {
        &self.header
    }

    /// Number of data rows.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether there are no data rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// An error unless there is at least one data row.
    pub fn require_rows(&self) -> Result<(), CsvError> {
        if self.rows.is_empty() {
            Err(CsvError::NoRows {
                path: self.path.clone(),
            })
        } else {
            Ok(())
        }
    }

    /// Index of an optional column.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.header.iter().position(|h| h == name)
    }

    /// Index of a required column.
    pub fn require_column(&self, name: &str) -> Result<usize, CsvError> {
        self.column(name).ok_or_else(|| CsvError::MissingColumn {
            path: self.path.clone(),
            column: name.to_string(),
            found: self.header.join(","),
        })
    }

    /// The line number (1-based, in the file) of data row `row`.
    pub fn line_of(&self, row: usize) -> usize {
        self.rows.get(row).map_or(0, |(line, _)| *line)
    }

    /// The raw text of a field.
    pub fn text(&self, row: usize, column: usize) -> &str {
        self.rows
            .get(row)
            .and_then(|(_, f)| f.get(column))
            .map_or("", String::as_str)
    }

    /// A finite number from a field.
    pub fn number(&self, row: usize, column: usize) -> Result<f64, CsvError> {
        let text = self.text(row, column);
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(CsvError::NotANumber {
                path: self.path.clone(),
                line: self.line_of(row),
                column: self.header.get(column).cloned().unwrap_or_default(),
                value: text.to_string(),
            }),
        }
    }

    /// An error about a row that parsed but makes no sense.
    pub fn invalid(&self, row: usize, message: impl Into<String>) -> CsvError {
        CsvError::Invalid {
            path: self.path.clone(),
            line: self.line_of(row),
            message: message.into(),
        }
    }

    /// Columns present in the header but not in `known`, for a one-line warning.
    pub fn unknown_columns(&self, known: &[&str]) -> Vec<String> {
        self.header
            .iter()
            .filter(|h| !known.contains(&h.as_str()))
            .cloned()
            .collect()
    }
}

/// A CSV file read row by row, for inputs larger than memory: the same header handling and
/// the same errors (file, line, column) as [`CsvTable`], in line order. Only the current line
/// is held.
#[derive(Debug)]
pub struct CsvStream {
    path: PathBuf,
    reader: std::io::BufReader<std::fs::File>,
    header: Vec<String>,
    line_text: String,
    /// Byte ranges of the current row's fields in `line_text`.
    fields: Vec<(usize, usize)>,
    line: usize,
    bytes_read: u64,
}

impl CsvStream {
    /// Open a file and read its header (blank lines before it are skipped).
    pub fn open(path: &Path) -> Result<Self, CsvError> {
        let file = std::fs::File::open(path).map_err(|source| CsvError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let mut stream = Self {
            path: path.to_path_buf(),
            reader: std::io::BufReader::with_capacity(1 << 20, file),
            header: Vec::new(),
            line_text: String::new(),
            fields: Vec::new(),
            line: 0,
            bytes_read: 0,
        };
        if !stream.next_nonblank_line()? {
            return Err(CsvError::Empty {
                path: path.to_path_buf(),
            });
        }
        stream.header = stream
            .line_text
            .trim_start_matches('\u{feff}')
            .split(',')
            .map(|h| h.trim().to_string())
            .collect();
        Ok(stream)
    }

    /// Read the next line that is not blank into `line_text`; false at the end of the file.
    fn next_nonblank_line(&mut self) -> Result<bool, CsvError> {
        use std::io::BufRead as _;
        loop {
            self.line_text.clear();
            let n = self
                .reader
                .read_line(&mut self.line_text)
                .map_err(|source| CsvError::Read {
                    path: self.path.clone(),
                    source,
                })?;
            if n == 0 {
                return Ok(false);
            }
            self.bytes_read += n as u64;
            self.line += 1;
            let trimmed = self.line_text.trim_end_matches(['\n', '\r']).len();
            self.line_text.truncate(trimmed);
            if !self.line_text.trim().is_empty() {
                return Ok(true);
            }
        }
    }

    /// Advance to the next data row; false at the end of the file. A row with the wrong
    /// number of fields is an error naming its line.
    pub fn next_row(&mut self) -> Result<bool, CsvError> {
        if !self.next_nonblank_line()? {
            return Ok(false);
        }
        self.fields.clear();
        let mut start = 0;
        for (i, b) in self.line_text.bytes().enumerate() {
            if b == b',' {
                self.fields.push((start, i));
                start = i + 1;
            }
        }
        self.fields.push((start, self.line_text.len()));
        if self.fields.len() != self.header.len() {
            return Err(CsvError::FieldCount {
                path: self.path.clone(),
                line: self.line,
                found: self.fields.len(),
                expected: self.header.len(),
            });
        }
        Ok(true)
    }

    /// The file being read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Column names in file order.
    pub fn header(&self) -> &[String] {
        &self.header
    }

    /// The line number (1-based) of the current row.
    pub fn line(&self) -> usize {
        self.line
    }

    /// Bytes of the file consumed so far (for progress).
    pub fn bytes_read(&self) -> u64 {
        self.bytes_read
    }

    /// Index of an optional column.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.header.iter().position(|h| h == name)
    }

    /// Index of a required column.
    pub fn require_column(&self, name: &str) -> Result<usize, CsvError> {
        self.column(name).ok_or_else(|| CsvError::MissingColumn {
            path: self.path.clone(),
            column: name.to_string(),
            found: self.header.join(","),
        })
    }

    /// Columns present in the header but not in `known`.
    pub fn unknown_columns(&self, known: &[&str]) -> Vec<String> {
        self.header
            .iter()
            .filter(|h| !known.contains(&h.as_str()))
            .cloned()
            .collect()
    }

    /// The raw text of a field of the current row.
    pub fn text(&self, column: usize) -> &str {
        self.fields
            .get(column)
            .map_or("", |&(a, b)| self.line_text[a..b].trim())
    }

    /// A finite number from a field of the current row.
    pub fn number(&self, column: usize) -> Result<f64, CsvError> {
        let text = self.text(column);
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(CsvError::NotANumber {
                path: self.path.clone(),
                line: self.line,
                column: self.header.get(column).cloned().unwrap_or_default(),
                value: text.to_string(),
            }),
        }
    }

    /// An error about the current row.
    pub fn invalid(&self, message: impl Into<String>) -> CsvError {
        CsvError::Invalid {
            path: self.path.clone(),
            line: self.line,
            message: message.into(),
        }
    }
}

/// Builds CSV text row by row with a fixed number format.
#[derive(Debug, Default)]
pub struct CsvWriter {
    text: String,
}

impl CsvWriter {
    /// A writer that starts with the given header.
    pub fn with_header(columns: &[&str]) -> Self {
        let mut text = columns.join(",");
        text.push('\n');
        Self { text }
    }

    /// Append a row of numbers, each printed with `decimals` digits after the point.
    pub fn row(&mut self, values: &[f64], decimals: usize) {
        for (i, v) in values.iter().enumerate() {
            if i > 0 {
                self.text.push(',');
            }
            let _ = write!(self.text, "{v:.decimals$}");
        }
        self.text.push('\n');
    }

    /// Append a row of already formatted fields.
    pub fn raw_row(&mut self, fields: &[String]) {
        self.text.push_str(&fields.join(","));
        self.text.push('\n');
    }

    /// The finished text.
    pub fn finish(self) -> String {
        self.text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_file_line_and_column() {
        let p = Path::new("s.csv");
        let t = CsvTable::parse(p, "a,b\n1,2\n\n3,NaN\n").unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t.number(0, 1).unwrap(), 2.0);
        let e = t.number(1, 1).unwrap_err().to_string();
        assert_eq!(
            e,
            "s.csv:4: column `b` holds `NaN`, which is not a finite number"
        );
        let e = t.require_column("c").unwrap_err().to_string();
        assert!(e.contains("no column `c`") && e.contains("a,b"), "{e}");
        let e = CsvTable::parse(p, "a,b\n1\n").unwrap_err().to_string();
        assert_eq!(e, "s.csv:2: 1 fields, the header has 2");
        assert!(matches!(
            CsvTable::parse(p, "\n\n"),
            Err(CsvError::Empty { .. })
        ));
        // The stream reports the same errors, at the same lines, as the table.
        let dir = std::env::temp_dir().join(format!("stu-hil-csvstream-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("s.csv");
        std::fs::write(&file, "\u{feff}a, b\r\n1,2\n\n3,NaN\n4\n").unwrap();
        let mut s = CsvStream::open(&file).unwrap();
        assert_eq!(s.header(), ["a", "b"]);
        assert!(s.next_row().unwrap());
        assert_eq!((s.line(), s.number(1).unwrap()), (2, 2.0));
        assert!(s.next_row().unwrap());
        let e = s.number(1).unwrap_err().to_string();
        assert!(
            e.ends_with("s.csv:4: column `b` holds `NaN`, which is not a finite number"),
            "{e}"
        );
        let e = s.next_row().unwrap_err().to_string();
        assert!(e.ends_with("s.csv:5: 1 fields, the header has 2"), "{e}");
        std::fs::write(&file, "\n\n").unwrap();
        assert!(matches!(
            CsvStream::open(&file),
            Err(CsvError::Empty { .. })
        ));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = CsvWriter::with_header(&["x", "y"]);
        w.row(&[1.0, -0.25], 3);
        assert_eq!(w.finish(), "x,y\n1.000,-0.250\n");
    }
}
