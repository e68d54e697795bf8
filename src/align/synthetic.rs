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
