use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp, StandardNormal};

use super::*;

/// `n × 4` rows with mean ≈ `offset`, sd ≈ 1 and correlated columns.
fn offset_data(n: usize, offset: f64, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n * 4);
    for _ in 0..n {
        let a: f64 = StandardNormal.sample(&mut rng);
        let b: f64 = StandardNormal.sample(&mut rng);
        out.extend_from_slice(&[
            offset + a,
            offset + 0.6 * a + 0.8 * b,
            -offset + b,
            3.0 * offset - a,
        ]);
    }
    out
}

/// Two-pass reference: mean by compensated (Neumaier) summation first, then centred products.
fn two_pass(data: &[f64], d: usize) -> (Vec<f64>, Mat<f64>) {
    let n = data.len() / d;
    let mut mean = vec![0.0; d];
    for (j, m) in mean.iter_mut().enumerate() {
        let (mut sum, mut comp) = (0.0f64, 0.0f64);
        for r in data.chunks_exact(d) {
            let t = sum + r[j];
            comp += if sum.abs() >= r[j].abs() {
                (sum - t) + r[j]
            } else {
                (r[j] - t) + sum
            };
            sum = t;
        }
        *m = (sum + comp) / n as f64;
    }
    let mut c = Mat::<f64>::zeros(d, d);
    for r in data.chunks_exact(d) {
        for i in 0..d {
            for j in 0..d {
                c[(i, j)] += (r[i] - mean[i]) * (r[j] - mean[j]);
            }
        }
    }
    (mean, Mat::from_fn(d, d, |i, j| c[(i, j)] / n as f64))
}

fn max_rel_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let scale = (0..a.nrows())
        .flat_map(|i| (0..a.ncols()).map(move |j| (i, j)))
        .map(|(i, j)| b[(i, j)].abs())
        .fold(0.0, f64::max);
    (0..a.nrows())
        .flat_map(|i| (0..a.ncols()).map(move |j| (i, j)))
        .map(|(i, j)| (a[(i, j)] - b[(i, j)]).abs() / scale)
        .fold(0.0, f64::max)
}

#[test]
fn streaming_moments_match_a_two_pass_reference_on_data_with_a_large_offset() {
    // Mean 1e8, sd 1: a naive one-pass Σx² − n m² would lose all digits here.
    let data = offset_data(20_000, 1e8, 1);
    let (mean, cov) = two_pass(&data, 4);
    for rows in [1usize, 7, 1000, 20_000] {
        let mut m = Moments::new(4);
        for c in data.chunks(rows * 4) {
            m.push_chunk(c).unwrap();
        }
        for (got, want) in m.mean().iter().zip(&mean) {
            // Relative tolerance 1e-15 on the mean (|mean| ≈ 1e8, so ≈ 1e-7 absolute).
            let e = (got - want).abs() / want.abs();
            assert!(e <= 1e-15, "chunk {rows}: mean relative error {e}");
        }
        // Relative tolerance 1e-12 on the covariance (scaled by its largest entry).
        let e = max_rel_diff(&m.covariance(), &cov);
        assert!(e < 1e-12, "chunk rows {rows}: relative error {e}");
    }
}

#[test]
fn streaming_moments_are_independent_of_chunking() {
    let data = offset_data(5_000, 1e8, 2);
    let mut reference = Moments::new(4);
    reference.push_chunk(&data).unwrap();
    for rows in [1usize, 3, 64, 4999] {
        let mut m = Moments::new(4);
        for c in data.chunks(rows * 4) {
            m.push_chunk(c).unwrap();
        }
        assert_eq!(m.count(), 5_000);
        let e = max_rel_diff(&m.covariance(), &reference.covariance());
        assert!(e < 1e-12);
    }
}

#[test]
fn merging_two_accumulators_equals_pushing_all_rows() {
    let data = offset_data(3_000, 10.0, 3);
    let (a, b) = data.split_at(1_234 * 4);
    let (mut ma, mut mb, mut all) = (Moments::new(4), Moments::new(4), Moments::new(4));
    ma.push_chunk(a).unwrap();
    mb.push_chunk(b).unwrap();
    all.push_chunk(&data).unwrap();
    ma.merge(&mb);
    assert!(max_rel_diff(&ma.covariance(), &all.covariance()) < 1e-12);
    assert!((ma.mean()[0] - all.mean()[0]).abs() < 1e-12);
}

#[test]
fn paired_chunks_give_the_cross_covariance_as_the_joint_off_diagonal_block() {
    let data = offset_data(2_000, 5.0, 4);
    let left: Vec<f64> = data.chunks_exact(4).flat_map(|r| r[..3].to_vec()).collect();
    let right: Vec<f64> = data.chunks_exact(4).map(|r| r[3]).collect();
    let mut joint = Moments::new(4);
    for (l, r) in left.chunks(300 * 3).zip(right.chunks(300)) {
        joint.push_pair_chunk(l, 3, r).unwrap();
    }
    let (_, cov) = two_pass(&data, 4);
    assert!(max_rel_diff(&joint.covariance(), &cov) < 1e-12);
    let block = joint.covariance_block(3..4, 0..3);
    assert!((block[(0, 0)] - cov[(3, 0)]).abs() < 1e-12);
}

#[test]
fn malformed_and_non_finite_chunks_are_rejected() {
    let mut m = Moments::new(3);
    assert!(matches!(
        m.push_chunk(&[1.0, 2.0]),
        Err(ChunkError::Ragged { .. })
    ));
    assert_eq!(
        m.push_chunk(&[1.0, f64::NAN, 2.0]),
        Err(ChunkError::NonFinite)
    );
    assert!(matches!(
        m.push_pair_chunk(&[1.0, 2.0, 3.0, 4.0], 2, &[1.0, 2.0, 3.0]),
        Err(ChunkError::UnequalPairRows { .. })
    ));
}

#[test]
fn sorted_eigen_is_decreasing_orthonormal_and_signed_by_the_largest_loading() {
    let c = Mat::from_fn(3, 3, |i, j| {
        [[4.0, 1.0, 0.5], [1.0, 3.0, -0.2], [0.5, -0.2, 1.0]][i][j]
    });
    let e = sorted_symmetric_eigen(&c).unwrap();
    assert!(e.values.windows(2).all(|w| w[0] >= w[1]));
    let recon = &e.vectors
        * Mat::from_fn(3, 3, |i, j| if i == j { e.values[i] } else { 0.0 })
        * e.vectors.transpose();
    assert!(max_rel_diff(&recon, &c) < 1e-13);
    for k in 0..3 {
        let col: Vec<f64> = (0..3).map(|i| e.vectors[(i, k)]).collect();
        let big = col
            .iter()
            .cloned()
            .fold(0.0f64, |a, b| if b.abs() > a.abs() { b } else { a });
        assert!(big > 0.0);
    }
}

#[test]
fn spd_solve_solves_the_ridge_system_without_an_inverse() {
    let s = Mat::from_fn(3, 3, |i, j| {
        [[4.0, 1.0, 0.5], [1.0, 3.0, -0.2], [0.5, -0.2, 1.0]][i][j]
    });
    let b = Mat::from_fn(3, 2, |i, j| (i + 2 * j) as f64 - 1.0);
    let x = spd_solve(&s, &b, 0.1).unwrap();
    let reg = Mat::from_fn(3, 3, |i, j| s[(i, j)] + if i == j { 0.1 } else { 0.0 });
    assert!(max_rel_diff(&(&reg * &x), &b) < 1e-13);
    assert_eq!(condition_number(&[4.0, 2.0, 0.5]), 8.0);
    assert_eq!(condition_number(&[1.0, 0.0]), f64::INFINITY);
}

#[test]
fn projected_skewness_of_an_exponential_latent_is_close_to_two() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let exp = Exp::new(1.0).unwrap();
    let data: Vec<f64> = (0..200_000)
        .map(|_| 7.0 + 2.0 * exp.sample(&mut rng))
        .collect();
    let mut m = Moments::new(1);
    m.push_chunk(&data).unwrap();
    let sd = m.std();
    let mut sk = ProjectedSkewness::new(&m.mean(), &sd, Mat::from_fn(1, 1, |_, _| -1.0));
    for c in data.chunks(999) {
        sk.push_chunk(c).unwrap();
    }
    // Flipping the direction flips the skewness; sampling error of skew at N = 2e5 is ≈ 0.03.
    assert!((sk.skewness()[0] + 2.0).abs() < 0.15, "{:?}", sk.skewness());
}

#[test]
fn the_first_column_whose_squares_overflow_is_named_and_finite_columns_are_not() {
    // Column 1 holds values of 1e200: (1e200)² = ∞ in the co-moment; 1e150 still squares fine.
    let rows: Vec<f64> = (0..50)
        .flat_map(|i| {
            let s = if i % 2 == 0 { 1.0 } else { -1.0 };
            [i as f64, s * 1e200, s * 1e150]
        })
        .collect();
    let mut m = Moments::new(3);
    m.push_chunk(&rows).unwrap();
    assert_eq!(m.overflowed_column(), Some(1));
    let mut ok = Moments::new(2);
    let finite: Vec<f64> = rows.chunks_exact(3).flat_map(|r| [r[0], r[2]]).collect();
    ok.push_chunk(&finite).unwrap();
    assert_eq!(ok.overflowed_column(), None);
    // 1e150 with ±1 signs: σ = 1e150 exactly (to rounding).
    assert!((ok.std()[1] / 1e150 - 1.0).abs() < 1e-12);
}

#[test]
fn the_compute_pool_runs_every_job_on_its_fixed_threads_and_contains_panics() {
    let pool = ComputePool::new(2);
    assert_eq!(pool.threads(), 2);
    let names: Vec<String> = (0..16)
        .map(|i| {
            pool.run(move || {
                let s = Mat::<f64>::from_fn(40, 40, |r, c| ((r * 7 + c * 3 + i) % 11) as f64);
                let p = s.transpose() * &s;
                assert!(p[(0, 0)] >= 0.0);
                std::thread::current().name().unwrap_or("").to_string()
            })
            .unwrap()
        })
        .collect();
    let mut distinct = names.clone();
    distinct.sort();
    distinct.dedup();
    assert!(distinct.len() <= 2, "{distinct:?}");
    assert!(
        distinct.iter().all(|n| n.starts_with("mantra-compute-")),
        "{distinct:?}"
    );
    let err = pool.run(|| -> u32 { panic!("bad job") }).unwrap_err();
    assert_eq!(err, "bad job");
    // The worker survived the panic.
    assert_eq!(pool.run(|| 7).unwrap(), 7);
    // submit delivers on the worker; dropping the pool drains the queue first.
    let (tx, rx) = std::sync::mpsc::channel();
    for i in 0..5 {
        let tx = tx.clone();
        pool.submit(move || i * i, move |r| tx.send(r.unwrap()).unwrap());
    }
    drop(pool);
    let mut got: Vec<i32> = rx.try_iter().collect();
    got.sort();
    assert_eq!(got, [0, 1, 4, 9, 16]);
}

/// `n × d` rows with column `j` of mean `offset · (j + 1)` (alternating signs), unit-scale
/// correlated spread, and a slow drift, so block means differ from the first row.
fn wide_offset_data(n: usize, d: usize, offset: f64, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n * d);
    for i in 0..n {
        let common: f64 = StandardNormal.sample(&mut rng);
        for j in 0..d {
            let e: f64 = StandardNormal.sample(&mut rng);
            let sign = if j % 2 == 0 { 1.0 } else { -1.0 };
            let drift = 3.0 * (i as f64 / n as f64);
            out.push(sign * offset * (j + 1) as f64 + drift + 0.5 * common * (j % 3) as f64 + e);
        }
    }
    out
}

#[test]
fn blocked_two_thread_and_paired_accumulation_match_a_two_pass_reference_at_a_1e8_offset() {
    // 3000 × 40 with an offset of 1e8: one chunk of it is split across two threads (3000 · 40²
    // multiply-adds is above the parallel threshold) and into blocks of 512 rows; the same
    // rows as a paired chunk (25 + 15 columns) must give the same moments.
    let (n, d, lc) = (3000, 40, 25);
    let data = wide_offset_data(n, d, 1e8, 11);
    let (mean, cov) = two_pass(&data, d);
    let left: Vec<f64> = data
        .chunks_exact(d)
        .flat_map(|r| r[..lc].to_vec())
        .collect();
    let right: Vec<f64> = data
        .chunks_exact(d)
        .flat_map(|r| r[lc..].to_vec())
        .collect();
    let mut whole = Moments::new(d);
    whole.push_chunk(&data).unwrap();
    let mut paired = Moments::new(d);
    paired.push_pair_chunk(&left, lc, &right).unwrap();
    let mut small = Moments::new(d);
    for (l, r) in left.chunks(97 * lc).zip(right.chunks(97 * (d - lc))) {
        small.push_pair_chunk(l, lc, r).unwrap();
    }
    for (name, m) in [("whole", &whole), ("paired", &paired), ("small", &small)] {
        assert_eq!(m.count(), n as u64);
        for (got, want) in m.mean().iter().zip(&mean) {
            // Relative tolerance 1e-15 on the means (|mean| ≥ 1e8).
            let e = (got - want).abs() / want.abs();
            assert!(e <= 1e-15, "{name}: mean relative error {e}");
        }
        // Relative tolerance 1e-12 on the covariance (scaled by its largest entry, O(1)).
        let e = max_rel_diff(&m.covariance(), &cov);
        assert!(e < 1e-12, "{name}: covariance relative error {e}");
        let c = m.comoment();
        assert!(
            (0..d).all(|i| (0..d).all(|j| c[(i, j)] == c[(j, i)])),
            "{name}"
        );
    }
}

#[test]
fn a_non_finite_value_in_a_later_block_rejects_the_chunk_and_leaves_the_moments_unchanged() {
    let (n, d) = (3000, 40);
    let mut data = wide_offset_data(n, d, 10.0, 12);
    let mut m = Moments::new(d);
    m.push_chunk(&data[..100 * d]).unwrap();
    let before = (m.count(), m.mean(), m.comoment().clone());
    data[2900 * d + 7] = f64::NAN;
    assert_eq!(m.push_chunk(&data), Err(ChunkError::NonFinite));
    data[2900 * d + 7] = 1.0;
    data[2950 * d + 35] = f64::INFINITY;
    let left: Vec<f64> = data
        .chunks_exact(d)
        .flat_map(|r| r[..30].to_vec())
        .collect();
    let right: Vec<f64> = data
        .chunks_exact(d)
        .flat_map(|r| r[30..].to_vec())
        .collect();
    assert_eq!(
        m.push_pair_chunk(&left, 30, &right),
        Err(ChunkError::NonFinite)
    );
    assert_eq!((m.count(), m.mean(), m.comoment().clone()), before);
}

#[test]
fn join_runs_both_halves_and_resumes_a_panic_of_either() {
    let v: Vec<u64> = (0..10_000).collect();
    let (a, b) = v.split_at(5_000);
    let (sa, sb) = pool::join(|| a.iter().sum::<u64>(), || b.iter().sum::<u64>());
    assert_eq!(sa + sb, v.iter().sum::<u64>());
    // Joins nested inside pool jobs (both pool threads busy joining) finish: the caller takes
    // a job back when no thread has started it.
    let outer = pool::join(
        || pool::global().run(|| pool::join(|| 1, || 2)).unwrap(),
        || pool::global().run(|| pool::join(|| 3, || 4)).unwrap(),
    );
    assert_eq!(outer, ((1, 2), (3, 4)));
    let r = std::panic::catch_unwind(|| pool::join(|| 1, || -> u32 { panic!("right half") }));
    assert!(r.is_err());
}

/// The centred row map refuses a chunk with a NaN or ±∞ in any block (also where that column's
/// weights are all zero, and on both halves of a split chunk), accepts finite values whose
/// product overflows, and keeps a 1e8 offset out of the product.
#[test]
fn the_centred_map_rejects_non_finite_rows_and_keeps_a_large_offset_out_of_the_product() {
    let (m, din, dout) = (3000, 5, 3);
    let mut w = Mat::<f64>::from_fn(din, dout, |i, j| 0.25 * (i as f64 + 1.0) - 0.1 * j as f64);
    for j in 0..dout {
        w[(2, j)] = 0.0; // column 2 of the input reaches no output
    }
    let centre = vec![1e8, -1e8, 5.0, 0.0, 3e7];
    let map = CentredMap::new(centre.clone(), w.clone(), vec![1.0, -2.0, 0.5]);
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let x: Vec<f64> = (0..m * din)
        .map(|k| {
            let z: f64 = StandardNormal.sample(&mut rng);
            centre[k % din] + z
        })
        .collect();
    let out = map.apply(&x).unwrap();
    for r in [0, 1, 1499, 1500, 2999] {
        for j in 0..dout {
            let want: f64 = [1.0, -2.0, 0.5][j]
                + (0..din)
                    .map(|i| (x[r * din + i] - centre[i]) * w[(i, j)])
                    .sum::<f64>();
            let got = out[r * dout + j];
            assert!(
                (got - want).abs() <= 1e-12 * (1.0 + want.abs()),
                "({r},{j}) {got} vs {want}"
            );
        }
    }
    for (row, col, bad) in [
        (2900, 2, f64::NAN),
        (10, 2, f64::INFINITY),
        (1700, 0, f64::NEG_INFINITY),
        (2999, 4, f64::NAN),
    ] {
        let mut y = x.clone();
        y[row * din + col] = bad;
        assert_eq!(
            map.apply(&y),
            Err(ChunkError::NonFinite),
            "{bad} at ({row},{col})"
        );
    }
    // Finite but huge: the product overflows to ±∞, which is the caller's to judge, not an error.
    let mut y = x.clone();
    y[7 * din + 1] = 1.5e308;
    y[7 * din + 4] = 1.5e308;
    let out = map.apply(&y).unwrap();
    assert!(out[7 * dout..8 * dout].iter().any(|v| !v.is_finite()));
}
