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
}

/// Opens a CSV (by default) or .npy (by extension) file.
pub fn open_matrix(
    path: &Path,
    columns: Option<Vec<String>>,
) -> Result<Box<dyn RowSource>, CliError> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    let file = File::open(path)
        .map_err(|e| CliError::local(format!("cannot open {}: {e}", path.display())))?;
    if is_npy {
        let names = columns.ok_or_else(|| {
            CliError::local("--columns is required for a .npy file (comma-separated names)")
        })?;
        Ok(Box::new(NpySource::open(file, names, path)?))
    } else {
        if columns.is_some() {
            return Err(CliError::local(
                "--columns is only for .npy files; a CSV file names its columns in its header row",
            ));
        }
        Ok(Box::new(CsvSource::open(file, path)?))
    }
}

struct CsvSource {
    reader: csv::Reader<BufReader<File>>,
    names: Vec<String>,
    record: csv::StringRecord,
    line: u64,
}

impl CsvSource {
    fn open(file: File, path: &Path) -> Result<Self, CliError> {
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .trim(csv::Trim::All)
            .from_reader(BufReader::with_capacity(1 << 20, file));
        let names: Vec<String> = reader
            .headers()
            .map_err(|e| {
                CliError::local(format!(
                    "{}: cannot read the header row: {e}",
                    path.display()
                ))
            })?
            .iter()
            .map(str::to_owned)
            .collect();
        if names.is_empty() || (names.len() == 1 && names[0].is_empty()) {
            return Err(CliError::local(format!(
                "{}: the file is empty; it needs a header row",
                path.display()
            )));
        }
        Ok(CsvSource {
            reader,
            names,
            record: csv::StringRecord::new(),
            line: 1,
        })
    }
}

impl RowSource for CsvSource {
    fn column_names(&self) -> &[String] {
        &self.names
    }

    fn read_rows(&mut self, max_rows: usize, out: &mut Vec<f64>) -> Result<usize, CliError> {
        let mut rows = 0;
        while rows < max_rows {
            let more = self
                .reader
                .read_record(&mut self.record)
                .map_err(|e| CliError::local(format!("CSV line {}: {e}", self.line + 1)))?;
            if !more {
                break;
            }
            self.line += 1;
            if self.record.len() != self.names.len() {
                return Err(CliError::local(format!(
                    "CSV line {}: {} fields, but the header has {}",
                    self.line,
                    self.record.len(),
                    self.names.len()
                )));
            }
            for (i, field) in self.record.iter().enumerate() {
                let value: f64 = field.parse().map_err(|_| {
                    CliError::local(format!(
                        "CSV line {}, column '{}': '{field}' is not a number",
                        self.line, self.names[i]
                    ))
                })?;
                out.push(value);
            }
            rows += 1;
        }
        Ok(rows)
    }

    fn position(&self) -> u64 {
        self.reader.position().byte()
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
    out: BufWriter<File>,
    cols: usize,
    buffer: ryu::Buffer,
}

impl CsvWriter {
    pub fn create(path: &Path, names: &[String]) -> Result<Self, CliError> {
        let file = File::create(path)
            .map_err(|e| CliError::local(format!("cannot create {}: {e}", path.display())))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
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
