//! Seeded synthetic paired data with a true latent linear relation (tests, benchmarks, demos).
//!
//! Latents `x ∈ R^r` have independent, skewed coordinates (centred exponentials) with
//! decreasing scales `r, r−1, …, 1` (or given ones, [`LatentLinear::with_latent_scales`]). Source rows are `d_s = P_s x + b_s + ε_s`, target rows
//! `d_t = P_t x + b_t + ε_t`, with `P` standard normal, offsets `b ~ offset · N(0, 1)` and noise
//! `ε ~ N(0, noise_sd²)`. Chunks are regenerated identically from the seed on every call, so a
//! pass over `N` rows never holds them all.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp, StandardNormal};

/// Parameters of the generator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatentLinearSpec {
    pub rows: usize,
    pub source_cols: usize,
    pub target_cols: usize,
    pub latent_dim: usize,
    pub noise_sd: f64,
    pub offset: f64,
    pub seed: u64,
}

/// The generator with its drawn mixing matrices.
#[derive(Debug, Clone)]
pub struct LatentLinear {
    pub spec: LatentLinearSpec,
    /// `r × D_s` row-major (row `x` times this gives the source row).
    pub p_s: Vec<f64>,
    /// `r × D_t` row-major.
    pub p_t: Vec<f64>,
    pub b_s: Vec<f64>,
    pub b_t: Vec<f64>,
    /// Scale of each latent coordinate (`r` entries).
    pub latent_scales: Vec<f64>,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

impl LatentLinear {
    pub fn new(spec: LatentLinearSpec) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let r = spec.latent_dim;
        let p_s = (0..r * spec.source_cols)
            .map(|_| normal(&mut rng))
            .collect();
        let p_t = (0..r * spec.target_cols)
            .map(|_| normal(&mut rng))
            .collect();
        let b_s = (0..spec.source_cols)
            .map(|_| spec.offset * normal(&mut rng))
            .collect();
        let b_t = (0..spec.target_cols)
            .map(|_| spec.offset * normal(&mut rng))
            .collect();
        Self {
            spec,
            p_s,
            p_t,
            b_s,
            b_t,
            latent_scales: (0..r).map(|k| (r - k) as f64).collect(),
        }
    }

    /// The generator with the latent scales replaced (e.g. a weak last latent, to test rules
    /// that must find it). `scales` must have `latent_dim` entries.
    pub fn with_latent_scales(spec: LatentLinearSpec, scales: &[f64]) -> Self {
        assert_eq!(scales.len(), spec.latent_dim, "one scale per latent");
        Self {
            latent_scales: scales.to_vec(),
            ..Self::new(spec)
        }
    }

    /// Paired chunks of at most `chunk_rows` rows: `(source m × D_s, target m × D_t)`.
    pub fn chunks(&self, chunk_rows: usize) -> impl Iterator<Item = (Vec<f64>, Vec<f64>)> + '_ {
        let mut rng = ChaCha8Rng::seed_from_u64(self.spec.seed.wrapping_add(0x9e37_79b9));
        let exp = Exp::new(1.0).expect("rate 1 is valid");
        let sp = self.spec;
        let mut done = 0usize;
        std::iter::from_fn(move || {
            if done >= sp.rows {
                return None;
            }
            let m = chunk_rows.max(1).min(sp.rows - done);
            done += m;
            let (ds, dt, r) = (sp.source_cols, sp.target_cols, sp.latent_dim);
            let mut s = Vec::with_capacity(m * ds);
            let mut t = Vec::with_capacity(m * dt);
            let mut x = vec![0.0; r];
            for _ in 0..m {
                for (k, xk) in x.iter_mut().enumerate() {
                    let e: f64 = exp.sample(&mut rng);
                    *xk = self.latent_scales[k] * (e - 1.0);
                }
                for c in 0..ds {
                    let v: f64 = (0..r).map(|k| x[k] * self.p_s[k * ds + c]).sum();
                    s.push(v + self.b_s[c] + sp.noise_sd * normal(&mut rng));
                }
                for c in 0..dt {
                    let v: f64 = (0..r).map(|k| x[k] * self.p_t[k * dt + c]).sum();
                    t.push(v + self.b_t[c] + sp.noise_sd * normal(&mut rng));
                }
            }
            Some((s, t))
        })
    }

    /// All rows at once (for small sets): `(source, target)`, row-major.
    pub fn generate(&self) -> (Vec<f64>, Vec<f64>) {
        let (mut s, mut t) = (Vec::new(), Vec::new());
        for (a, b) in self.chunks(4096) {
            s.extend(a);
            t.extend(b);
        }
        (s, t)
    }
}

/// Parameters of [`PeriodicCurve`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeriodicCurveSpec {
    /// Latent dimension `J` (≥ 1, ≤ `cols`).
    pub latent_dim: usize,
    /// Data columns `D` of both sides, a power of two (the embedding is Hadamard-based).
    pub cols: usize,
    pub source_rows: usize,
    pub target_rows: usize,
    /// Standard deviation of the isotropic noise added to every latent coordinate (before
    /// the embedding, so also to the `D − J` empty ones).
    pub noise_sd: f64,
    pub seed: u64,
}

/// One periodic latent curve seen by two robots: latent coordinate `k < J` of a row is
/// `a_k sin(h_k u + φ_k)` with harmonics `h_k = k + 1`, amplitudes `a_k = 2 · 0.8^k`
/// (distinct, so PCA identifies each axis) and phases `φ_k ~ U(0, 2π)`, where the phase
/// `u ~ U(0, 2π)` is drawn independently for every row of either side (unpaired samples).
/// Coordinates `J..D` are 0; isotropic noise `N(0, noise_sd²)` is added to all `D`, and the
/// row is embedded as `d = Q x + b` with a different orthogonal `Q` and offset `b` per side.
///
/// `Q = S₁ P₁ H P₂ S₂` (`H` the normalized Sylvester–Hadamard matrix, `P` random
/// permutations, `S` random sign diagonals) is a random orthogonal map whose entries all have
/// magnitude `1/√D`, so every data column has the same variance `Σ_k a_k²/(2D) + noise_sd²`:
/// the per-column standardization of the PCA scales all columns alike, and the standardized
/// PCA recovers the latent axes on both sides up to sampling error. (A generic orthogonal map
/// gives unequal column variances; standardizing them mixes the latent axes differently on the
/// two sides, and then no sign pattern is right.)
///
/// Shifting `u` by `π` flips every odd harmonic (`k` even) together, so the pattern that
/// flips exactly those latents maps the curve onto itself: two sign patterns are right.
#[derive(Debug, Clone)]
pub struct PeriodicCurve {
    pub spec: PeriodicCurveSpec,
    pub amplitudes: Vec<f64>,
    pub harmonics: Vec<f64>,
    pub phases: Vec<f64>,
    /// `D × D` row-major embeddings.
    pub q_s: Vec<f64>,
    pub q_t: Vec<f64>,
    pub b_s: Vec<f64>,
    pub b_t: Vec<f64>,
}

/// A random `D × D` orthogonal matrix with entries `±1/√D` (see [`PeriodicCurve`]).
fn random_hadamard(rng: &mut ChaCha8Rng, d: usize) -> Vec<f64> {
    let h = |r: usize, c: usize| {
        if (r & c).count_ones().is_multiple_of(2) {
            1.0
        } else {
            -1.0
        }
    };
    let perm = |rng: &mut ChaCha8Rng| rand::seq::index::sample(rng, d, d).into_vec();
    let (p1, p2) = (perm(rng), perm(rng));
    let s1: Vec<f64> = (0..d)
        .map(|_| if rng.random_bool(0.5) { -1.0 } else { 1.0 })
        .collect();
    let s2: Vec<f64> = (0..d)
        .map(|_| if rng.random_bool(0.5) { -1.0 } else { 1.0 })
        .collect();
    let norm = 1.0 / (d as f64).sqrt();
    (0..d * d)
        .map(|k| {
            let (r, c) = (k / d, k % d);
            s1[r] * h(p1[r], p2[c]) * s2[c] * norm
        })
        .collect()
}

impl PeriodicCurve {
    pub fn new(spec: PeriodicCurveSpec) -> Self {
        assert!(
            spec.cols.is_power_of_two() && (1..=spec.cols).contains(&spec.latent_dim),
            "cols must be a power of two and 1 <= latent_dim <= cols"
        );
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let j = spec.latent_dim;
        let phases = (0..j)
            .map(|_| rng.random_range(0.0..std::f64::consts::TAU))
            .collect();
        let q_s = random_hadamard(&mut rng, spec.cols);
        let q_t = random_hadamard(&mut rng, spec.cols);
        let b_s = (0..spec.cols).map(|_| 3.0 * normal(&mut rng)).collect();
        let b_t = (0..spec.cols).map(|_| 3.0 * normal(&mut rng)).collect();
        Self {
            spec,
            amplitudes: (0..j).map(|k| 2.0 * 0.8f64.powi(k as i32)).collect(),
            harmonics: (0..j).map(|k| (k + 1) as f64).collect(),
            phases,
            q_s,
            q_t,
            b_s,
            b_t,
        }
    }

    /// The latent point of phase `u` (`J` values, noise-free).
    pub fn latent(&self, u: f64) -> Vec<f64> {
        (0..self.spec.latent_dim)
            .map(|k| self.amplitudes[k] * (self.harmonics[k] * u + self.phases[k]).sin())
            .collect()
    }

    fn rows(&self, n: usize, q: &[f64], b: &[f64], rng: &mut ChaCha8Rng) -> Vec<f64> {
        let d = self.spec.cols;
        let mut out = Vec::with_capacity(n * d);
        let mut x = vec![0.0; d];
        for _ in 0..n {
            let u = rng.random_range(0.0..std::f64::consts::TAU);
            let l = self.latent(u);
            for (k, xk) in x.iter_mut().enumerate() {
                *xk = l.get(k).copied().unwrap_or(0.0) + self.spec.noise_sd * normal(rng);
            }
            for r in 0..d {
                let v: f64 = (0..d).map(|k| q[r * d + k] * x[k]).sum();
                out.push(v + b[r]);
            }
        }
        out
    }

    /// `(source, target)` rows, row-major, each side with its own phases.
    pub fn generate(&self) -> (Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(self.spec.seed.wrapping_add(0x5eed));
        let s = self.rows(self.spec.source_rows, &self.q_s, &self.b_s, &mut rng);
        let t = self.rows(self.spec.target_rows, &self.q_t, &self.b_t, &mut rng);
        (s, t)
    }
}

/// Link lengths of [`planar_arm_rows`].
pub const PLANAR_ARM_LINKS: (f64, f64) = (0.6, 0.4);

/// The forward kinematics of the two-link planar arm of [`planar_arm_rows`]:
/// `x = l₁ cos q₁ + l₂ cos(q₁ + q₂)`, `y = l₁ sin q₁ + l₂ sin(q₁ + q₂)`.
pub fn planar_arm_kinematics(q1: f64, q2: f64) -> (f64, f64) {
    two_link_planar(PLANAR_ARM_LINKS, q1, q2)
}

/// The end effector of a two-link planar arm with links `(l₁, l₂)` at `(q₁, q₂)`.
pub fn two_link_planar((l1, l2): (f64, f64), q1: f64, q2: f64) -> (f64, f64) {
    (
        l1 * q1.cos() + l2 * (q1 + q2).cos(),
        l1 * q1.sin() + l2 * (q1 + q2).sin(),
    )
}

/// `n` seeded pairs of rows `(q1, q2, x, y)` of two planar arms at the same joint angles,
/// with links `links_s` and `links_t`: joint angles uniform on `q₁ ∈ [−1.2, 1.2]`,
/// `q₂ ∈ [0.2, 2.4]`, wide enough that one arm's end effector is a nonlinear function of the
/// other's row. `(source, target)`, row-major.
pub fn planar_arm_pair(
    n: usize,
    links_s: (f64, f64),
    links_t: (f64, f64),
    seed: u64,
) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut s, mut t) = (Vec::with_capacity(4 * n), Vec::with_capacity(4 * n));
    for _ in 0..n {
        let q1 = rng.random_range(-1.2..1.2);
        let q2 = rng.random_range(0.2..2.4);
        for (rows, links) in [(&mut s, links_s), (&mut t, links_t)] {
            let (x, y) = two_link_planar(links, q1, q2);
            rows.extend([q1, q2, x, y]);
        }
    }
    (s, t)
}

/// `n` seeded rows `(q1, q2, x, y)` of a two-link planar arm: joint angles uniform on the
/// box `q₁ ∈ [−0.5, 1.5]`, `q₂ ∈ [0.3, 2.0]` (asymmetric, so no reflection of the data maps it
/// onto itself) and the end-effector position by [`planar_arm_kinematics`].
pub fn planar_arm_rows(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .flat_map(|_| {
            let q1 = rng.random_range(-0.5..1.5);
            let q2 = rng.random_range(0.3..2.0);
            let (x, y) = planar_arm_kinematics(q1, q2);
            [q1, q2, x, y]
        })
        .collect()
}

/// Another robot's view of 4-column rows: columns permuted `(2, 0, 3, 1)`, scaled by
/// `(2, −1, 0.5, −3)` and offset by `10 c`. A linear image that the standardized PCA sees as
/// the same latents up to their signs.
pub fn signed_permutation_of_four(rows: &[f64]) -> Vec<f64> {
    let (perm, scale) = ([2usize, 0, 3, 1], [2.0, -1.0, 0.5, -3.0]);
    rows.chunks_exact(4)
        .flat_map(|r| (0..4).map(move |c| scale[c] * r[perm[c]] + 10.0 * c as f64))
        .collect()
}
