//! Reading CSV and .npy matrices and writing CSV. Values are written with the shortest
//! representation that parses back to the same f64 (ryu), so a download round-trips
//! exactly.

use super::client::CliError;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;

/// A source of rows: the column names, and a way to pull row-major values in blocks.
pub trait RowSource: Send {
    fn column_names(&self) -> &[String];
    /// Appends up to `max_rows` rows to `out`; returns how many were read (0 at the end).
    fn read_rows(&mut self, max_rows: usize, out: &mut Vec<f64>) -> Result<usize, CliError>;
    /// Bytes of the file consumed so far, for progress.
    fn position(&self) -> u64;
    /// What reading the file changed or assumed (a dropped index column), one sentence each.
    fn warnings(&self) -> Vec<String> {
        Vec::new()
    }
}

/// What the CSV reader accepts, for `--help` and the README.
pub const CSV_CONVENTIONS: &str = "\
CSV files: a UTF-8 BOM is skipped; numpy's '# ' before the header row (np.savetxt with
header=...) is stripped, and later lines that start with '#' are comments; an unnamed first
column (pandas' index, from df.to_csv() without index=False) is dropped with a warning; the
delimiter (comma, tab, semicolon or whitespace) is detected from the header row unless
--delimiter is given.";

/// How a column separator is chosen: one byte, or any run of spaces and tabs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delimiter {
    Byte(u8),
    Whitespace,
}

impl std::str::FromStr for Delimiter {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "comma" | "," => Delimiter::Byte(b','),
            "tab" | "\\t" | "\t" => Delimiter::Byte(b'\t'),
            "semicolon" | ";" => Delimiter::Byte(b';'),
            "whitespace" | "space" | " " => Delimiter::Whitespace,
            other if other.len() == 1 && other.is_ascii() && other != "\"" && other != "#" => {
                Delimiter::Byte(other.as_bytes()[0])
            }
            other => {
                return Err(format!(
                    "'{other}': give comma, tab, semicolon, whitespace or one ASCII character"
                ));
            }
        })
    }
}

impl std::fmt::Display for Delimiter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Delimiter::Byte(b',') => f.write_str("comma"),
            Delimiter::Byte(b'\t') => f.write_str("tab"),
            Delimiter::Byte(b';') => f.write_str("semicolon"),
            Delimiter::Byte(b) => write!(f, "'{}'", *b as char),
            Delimiter::Whitespace => f.write_str("whitespace"),
        }
    }
}

/// The delimiter a header line uses: the most frequent of comma, tab and semicolon outside
/// double quotes (ties in that order), else whitespace when the line has several words,
/// else comma (a file of one column).
pub fn detect_delimiter(header: &str) -> Delimiter {
    let mut counts = [0usize; 3];
    let mut quoted = false;
    for c in header.chars() {
        match c {
            '"' => quoted = !quoted,
            ',' if !quoted => counts[0] += 1,
            '\t' if !quoted => counts[1] += 1,
            ';' if !quoted => counts[2] += 1,
            _ => {}
        }
    }
    let best = (0..3).fold(0, |best, i| if counts[i] > counts[best] { i } else { best });
    if counts[best] > 0 {
        return Delimiter::Byte([b',', b'\t', b';'][best]);
    }
    if header.split_whitespace().count() > 1 {
        Delimiter::Whitespace
    } else {
        Delimiter::Byte(b',')
    }
}

/// How to read a matrix file.
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    /// Column names for a .npy file (`--columns`); a CSV file has its own.
    pub columns: Option<Vec<String>>,
    /// The names a .npy file takes when `columns` is unset: the model's or the alignment's
    /// input columns. Without either, a .npy file is refused.
    pub default_columns: Option<Vec<String>>,
    /// The CSV delimiter; detected from the header row when unset.
    pub delimiter: Option<Delimiter>,
}

/// Opens a CSV (by default) or .npy (by extension) file.
pub fn open_matrix(path: &Path, options: ReadOptions) -> Result<Box<dyn RowSource>, CliError> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    let file = File::open(path)
        .map_err(|e| CliError::local(format!("cannot open {}: {e}", path.display())))?;
    if is_npy {
        if options.delimiter.is_some() {
            return Err(CliError::local("--delimiter is only for CSV files"));
        }
        let names = options.columns.or(options.default_columns).ok_or_else(|| {
            CliError::local("--columns is required for a .npy file (comma-separated names)")
        })?;
        Ok(Box::new(NpySource::open(file, names, path)?))
    } else {
        if options.columns.is_some() {
            return Err(CliError::local(
                "--columns is only for .npy files; a CSV file names its columns in its header row",
            ));
        }
        Ok(Box::new(CsvSource::open(file, path, options.delimiter)?))
    }
}

/// A CSV file as people write it: a UTF-8 BOM, numpy's `# ` before the header
/// (`np.savetxt(…, header=…)`), `#` comment lines (its footer), pandas' unnamed index column
/// (dropped, with a warning) and comma, tab, semicolon or whitespace delimiters.
struct CsvSource {
    rows: CsvRows,
    names: Vec<String>,
    /// Whether every row's first field is an unnamed index column to skip.
    skip_first: bool,
    /// Bytes of the header line, for the progress position.
    header_bytes: u64,
    warnings: Vec<String>,
}

enum CsvRows {
    Delimited {
        reader: csv::Reader<BufReader<File>>,
        record: csv::StringRecord,
    },
    Whitespace {
        reader: BufReader<File>,
        line: String,
        line_number: u64,
        position: u64,
    },
}

impl CsvSource {
    fn open(file: File, path: &Path, delimiter: Option<Delimiter>) -> Result<Self, CliError> {
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let mut first = String::new();
        let header_bytes = std::io::BufRead::read_line(&mut reader, &mut first).map_err(|e| {
            CliError::local(format!(
                "{}: cannot read the header row: {e}",
                path.display()
            ))
        })? as u64;
        let mut line = first
            .trim_start_matches('\u{feff}')
            .trim_end_matches(['\n', '\r']);
        if let Some(rest) = line.strip_prefix('#') {
            line = rest.trim_start();
        }
        let delimiter = delimiter.unwrap_or_else(|| detect_delimiter(line));
        let mut names: Vec<String> = match delimiter {
            Delimiter::Whitespace => line.split_whitespace().map(str::to_owned).collect(),
            Delimiter::Byte(b) => {
                let mut header = csv::ReaderBuilder::new()
                    .has_headers(false)
                    .delimiter(b)
                    .trim(csv::Trim::All)
                    .from_reader(line.as_bytes());
                let mut record = csv::StringRecord::new();
                header.read_record(&mut record).map_err(|e| {
                    CliError::local(format!(
                        "{}: cannot read the header row: {e}",
                        path.display()
                    ))
                })?;
                record.iter().map(str::to_owned).collect()
            }
        };
        if names.is_empty() || (names.len() == 1 && names[0].is_empty()) {
            return Err(CliError::local(format!(
                "{}: the file is empty; it needs a header row",
                path.display()
            )));
        }
        let mut warnings = Vec::new();
        let skip_first = names.len() > 1
            && (names[0].is_empty() || names[0] == "Unnamed: 0")
            && names[1..].iter().all(|n| !n.is_empty());
        if skip_first {
            names.remove(0);
            warnings.push(format!(
                "{}: dropped the unnamed first column, an index (pandas writes one unless \
                 to_csv(index=False))",
                path.display()
            ));
        }
        let rows = match delimiter {
            Delimiter::Whitespace => CsvRows::Whitespace {
                reader,
                line: String::new(),
                line_number: 1,
                position: header_bytes,
            },
            Delimiter::Byte(b) => CsvRows::Delimited {
                reader: csv::ReaderBuilder::new()
                    .has_headers(false)
                    .delimiter(b)
                    .comment(Some(b'#'))
                    .flexible(true)
                    .trim(csv::Trim::All)
                    .from_reader(reader),
                record: csv::StringRecord::new(),
            },
        };
        Ok(CsvSource {
            rows,
            names,
            skip_first,
            header_bytes,
            warnings,
        })
    }

    /// Reads the next data row into `rows`'s buffer; its line number, `None` at the end.
    fn next_row(&mut self) -> Result<Option<u64>, CliError> {
        match &mut self.rows {
            CsvRows::Delimited { reader, record } => {
                let more = reader.read_record(record).map_err(|e| {
                    let line = e.position().map_or(0, |p| p.line() + 1);
                    CliError::local(format!("CSV line {line}: {e}"))
                })?;
                Ok(more.then(|| record.position().map_or(0, |p| p.line() + 1)))
            }
            CsvRows::Whitespace {
                reader,
                line,
                line_number,
                position,
            } => loop {
                line.clear();
                let n = std::io::BufRead::read_line(reader, line)
                    .map_err(|e| CliError::local(format!("line {}: {e}", *line_number + 1)))?;
                if n == 0 {
                    return Ok(None);
                }
                *line_number += 1;
                *position += n as u64;
                let text = line.trim();
                if !text.is_empty() && !text.starts_with('#') {
                    return Ok(Some(*line_number));
                }
            },
        }
    }
}

impl RowSource for CsvSource {
    fn column_names(&self) -> &[String] {
        &self.names
    }

    fn read_rows(&mut self, max_rows: usize, out: &mut Vec<f64>) -> Result<usize, CliError> {
        let mut rows = 0;
        let skip = usize::from(self.skip_first);
        while rows < max_rows {
            let Some(line) = self.next_row()? else {
                break;
            };
            // The fields are parsed where they lie, in the reader's buffer.
            let (count, fields): (usize, Box<dyn Iterator<Item = &str>>) = match &self.rows {
                CsvRows::Delimited { record, .. } => (record.len(), Box::new(record.iter())),
                CsvRows::Whitespace { line, .. } => (
                    line.split_whitespace().count(),
                    Box::new(line.split_whitespace()),
                ),
            };
            if count != self.names.len() + skip {
                return Err(CliError::local(format!(
                    "CSV line {line}: {count} fields, but the header has {}",
                    self.names.len() + skip
                )));
            }
            for (name, field) in self.names.iter().zip(fields.skip(skip)) {
                let value: f64 = field.parse().map_err(|_| {
                    CliError::local(format!(
                        "CSV line {line}, column '{name}': '{field}' is not a number"
                    ))
                })?;
                out.push(value);
            }
            rows += 1;
        }
        Ok(rows)
    }

    fn position(&self) -> u64 {
        match &self.rows {
            CsvRows::Delimited { reader, .. } => self.header_bytes + reader.position().byte(),
            CsvRows::Whitespace { position, .. } => *position,
        }
    }

    fn warnings(&self) -> Vec<String> {
        self.warnings.clone()
    }
}

/// Rows already in memory (for example a simulator recording).
pub struct MemorySource {
    names: Vec<String>,
    values: Vec<f64>,
    next: usize,
}

impl MemorySource {
    /// `values` is row-major with `names.len()` columns.
    pub fn new(names: Vec<String>, values: Vec<f64>) -> Self {
        MemorySource {
            names,
            values,
            next: 0,
        }
    }
}

impl RowSource for MemorySource {
    fn column_names(&self) -> &[String] {
        &self.names
    }

    fn read_rows(&mut self, max_rows: usize, out: &mut Vec<f64>) -> Result<usize, CliError> {
        let cols = self.names.len().max(1);
        let end = (self.next + max_rows * cols).min(self.values.len());
        out.extend_from_slice(&self.values[self.next..end]);
        let rows = (end - self.next) / cols;
        self.next = end;
        Ok(rows)
    }

    fn position(&self) -> u64 {
        (self.next * 8) as u64
    }
}

#[derive(Clone, Copy)]
enum NpyType {
    F8,
    F4,
    I8,
    I4,
}

impl NpyType {
    fn size(self) -> usize {
        match self {
            NpyType::F8 | NpyType::I8 => 8,
            NpyType::F4 | NpyType::I4 => 4,
        }
    }

    fn decode(self, b: &[u8]) -> f64 {
        match self {
            NpyType::F8 => f64::from_le_bytes(b.try_into().expect("8 bytes")),
            NpyType::F4 => f64::from(f32::from_le_bytes(b.try_into().expect("4 bytes"))),
            NpyType::I8 => i64::from_le_bytes(b.try_into().expect("8 bytes")) as f64,
            NpyType::I4 => f64::from(i32::from_le_bytes(b.try_into().expect("4 bytes"))),
        }
    }
}

struct NpySource {
    reader: BufReader<File>,
    names: Vec<String>,
    dtype: NpyType,
    rows_left: u64,
    position: u64,
    buf: Vec<u8>,
}

impl NpySource {
    fn open(file: File, names: Vec<String>, path: &Path) -> Result<Self, CliError> {
        let bad = |why: &str| {
            CliError::local(format!(
                "{}: not a supported .npy file: {why}",
                path.display()
            ))
        };
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let mut magic = [0u8; 8];
        reader
            .read_exact(&mut magic)
            .map_err(|_| bad("too short"))?;
        if &magic[..6] != b"\x93NUMPY" {
            return Err(bad("missing the \\x93NUMPY magic"));
        }
        let header_len = if magic[6] == 1 {
            let mut n = [0u8; 2];
            reader
                .read_exact(&mut n)
                .map_err(|_| bad("truncated header"))?;
            u16::from_le_bytes(n) as usize
        } else {
            let mut n = [0u8; 4];
            reader
                .read_exact(&mut n)
                .map_err(|_| bad("truncated header"))?;
            u32::from_le_bytes(n) as usize
        };
        let mut header = vec![0u8; header_len];
        reader
            .read_exact(&mut header)
            .map_err(|_| bad("truncated header"))?;
        let header = String::from_utf8_lossy(&header).replace(' ', "");
        let descr = dict_value(&header, "descr").ok_or_else(|| bad("no descr"))?;
        let dtype = match descr.trim_matches(|c| c == '\'' || c == '"') {
            "<f8" => NpyType::F8,
            "<f4" => NpyType::F4,
            "<i8" => NpyType::I8,
            "<i4" => NpyType::I4,
            other => {
                return Err(bad(&format!(
                    "dtype {other}; use little-endian float64, float32, int64 or int32"
                )));
            }
        };
        if dict_value(&header, "fortran_order").is_some_and(|v| v.starts_with("True")) {
            return Err(bad("Fortran order; save np.ascontiguousarray(a) instead"));
        }
        let shape = dict_value(&header, "shape").ok_or_else(|| bad("no shape"))?;
        let dims: Vec<u64> = shape
            .trim_start_matches('(')
            .split(')')
            .next()
            .unwrap_or("")
            .split(',')
            .filter(|s| !s.is_empty())
            .map(|s| s.parse().map_err(|_| bad("unreadable shape")))
            .collect::<Result<_, _>>()?;
        let (rows, cols) = match dims.as_slice() {
            [r] => (*r, 1),
            [r, c] => (*r, *c),
            _ => return Err(bad("only 1-D and 2-D arrays are supported")),
        };
        if cols != names.len() as u64 {
            return Err(CliError::local(format!(
                "--columns names {} columns but the array has {cols}",
                names.len()
            )));
        }
        Ok(NpySource {
            reader,
            names,
            dtype,
            rows_left: rows,
            position: 0,
            buf: Vec::new(),
        })
    }
}

/// The raw text of `'key':value` in a .npy header dict (spaces removed).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let start = header.find(&format!("'{key}':"))? + key.len() + 3;
    let rest = &header[start..];
    let end = if rest.starts_with('(') {
        rest.find(')').map_or(rest.len(), |i| i + 1)
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    Some(&rest[..end])
}

impl RowSource for NpySource {
    fn column_names(&self) -> &[String] {
        &self.names
    }

    fn read_rows(&mut self, max_rows: usize, out: &mut Vec<f64>) -> Result<usize, CliError> {
        let rows = (max_rows as u64).min(self.rows_left) as usize;
        let width = self.names.len() * self.dtype.size();
        self.buf.resize(rows * width, 0);
        self.reader
            .read_exact(&mut self.buf)
            .map_err(|e| CliError::local(format!(".npy data ends early: {e}")))?;
        out.extend(
            self.buf
                .chunks_exact(self.dtype.size())
                .map(|b| self.dtype.decode(b)),
        );
        self.rows_left -= rows as u64;
        self.position += self.buf.len() as u64;
        Ok(rows)
    }

    fn position(&self) -> u64 {
        self.position
    }
}

/// Writes a CSV file with a header row; values in shortest round-trip form.
pub struct CsvWriter {
    out: BufWriter<Box<dyn Write + Send>>,
    cols: usize,
    buffer: ryu::Buffer,
}

impl CsvWriter {
    /// A CSV file at `path`, or standard output when `path` is `-`.
    pub fn create(path: &Path, names: &[String]) -> Result<Self, CliError> {
        if is_stdout(path) {
            return Self::to_writer(Box::new(std::io::stdout()), names);
        }
        let file = File::create(path)
            .map_err(|e| CliError::local(format!("cannot create {}: {e}", path.display())))?;
        Self::to_writer(Box::new(file), names)
    }

    fn to_writer(sink: Box<dyn Write + Send>, names: &[String]) -> Result<Self, CliError> {
        let mut out = BufWriter::with_capacity(1 << 20, sink);
        let header: Vec<String> = names.iter().map(|n| csv_field(n)).collect();
        writeln!(out, "{}", header.join(",")).map_err(write_error)?;
        Ok(CsvWriter {
            out,
            cols: names.len(),
            buffer: ryu::Buffer::new(),
        })
    }

    pub fn write_values(&mut self, values: &[f64]) -> Result<(), CliError> {
        for row in values.chunks(self.cols.max(1)) {
            for (i, v) in row.iter().enumerate() {
                if i > 0 {
                    self.out.write_all(b",").map_err(write_error)?;
                }
                self.out
                    .write_all(self.buffer.format(*v).as_bytes())
                    .map_err(write_error)?;
            }
            self.out.write_all(b"\n").map_err(write_error)?;
        }
        Ok(())
    }

    pub fn finish(mut self) -> Result<(), CliError> {
        self.out.flush().map_err(write_error)
    }
}

/// The positions in `file_columns` of each of `wanted`, which the model or alignment `what`
/// takes; a missing one is an error naming `path`.
pub fn pick_columns(
    path: &Path,
    file_columns: &[String],
    wanted: &[String],
    what: &str,
) -> Result<Vec<usize>, CliError> {
    wanted
        .iter()
        .map(|name| {
            file_columns.iter().position(|c| c == name).ok_or_else(|| {
                CliError::local(format!(
                    "{}: no column '{name}'; {what} {}",
                    path.display(),
                    wanted.join(",")
                ))
            })
        })
        .collect()
}

/// Whether an output path means standard output (`-`).
pub fn is_stdout(path: &Path) -> bool {
    path.as_os_str() == "-"
}

fn csv_field(name: &str) -> String {
    if name.contains([',', '"', '\n', '\r']) || name.trim() != name {
        format!("\"{}\"", name.replace('"', "\"\""))
    } else {
        name.to_owned()
    }
}

fn write_error(e: std::io::Error) -> CliError {
    CliError::local(format!("cannot write the output file: {e}"))
}
