//! A plain-data row-major matrix.

use faer::Mat;

/// Row-major dense matrix: element `(i, j)` is `data[i * cols + j]`.
///
/// Plain data on purpose: the service layer copies `data` into protobuf as little-endian f64
/// bytes with the shape, and numpy reads it with `frombuffer(...).reshape(rows, cols)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
}

impl Matrix {
    /// All-zero `rows × cols` matrix.
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            data: vec![0.0; rows * cols],
        }
    }

    /// Builds a matrix from row-major data; `None` if `data.len() != rows * cols`.
    pub fn from_row_major(rows: usize, cols: usize, data: Vec<f64>) -> Option<Self> {
        (data.len() == rows * cols).then_some(Self { rows, cols, data })
    }

    /// Element `(i, j)`.
    pub fn get(&self, i: usize, j: usize) -> f64 {
        self.data[i * self.cols + j]
    }

    /// Copies into a `faer::Mat`.
    pub fn to_faer(&self) -> Mat<f64> {
        Mat::from_fn(self.rows, self.cols, |i, j| self.get(i, j))
    }

    /// Copies a `faer` matrix (any view) into plain data.
    pub fn from_faer(m: faer::MatRef<'_, f64>) -> Self {
        let mut data = Vec::with_capacity(m.nrows() * m.ncols());
        for i in 0..m.nrows() {
            for j in 0..m.ncols() {
                data.push(m[(i, j)]);
            }
        }
        Self {
            rows: m.nrows(),
            cols: m.ncols(),
            data,
        }
    }

    /// True if every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.data.iter().all(|x| x.is_finite())
    }
}

/// Views a row-major chunk of `rows × cols` values as a faer matrix (copy; chunk-sized).
pub fn chunk_to_faer(chunk: &[f64], cols: usize) -> Mat<f64> {
    let rows = chunk.len().checked_div(cols).unwrap_or(0);
    Mat::from_fn(rows, cols, |i, j| chunk[i * cols + j])
}
