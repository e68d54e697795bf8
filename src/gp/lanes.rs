//! Four f64 lanes for the dense kernels: an AVX `__m256d` when the CPU has AVX2 (detected at
//! run time), four scalars otherwise. Kernels are written once, generic over [`Simd`]. The
//! operations are lane-wise adds, subtractions and multiplies (never fused) and one fixed
//! horizontal sum, (v₀ + v₂) + (v₁ + v₃), so both implementations give the same results bit
//! for bit.

/// A 4-lane f64 instruction set; a value of the implementing type is the proof that it can
/// run on this CPU.
pub(crate) trait Simd: Copy {
    type V: Copy;
    fn zero(self) -> Self::V;
    fn splat(self, x: f64) -> Self::V;
    /// The first four entries of `s` (panics if shorter).
    fn load(self, s: &[f64]) -> Self::V;
    /// Writes the lanes to the first four entries of `s` (panics if shorter).
    fn store(self, v: Self::V, s: &mut [f64]);
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    fn div(self, a: Self::V, b: Self::V) -> Self::V;
    /// (v₀ + v₂) + (v₁ + v₃).
    fn hsum(self, v: Self::V) -> f64;
    /// acc + a·b (a multiply, then an add).
    #[inline(always)]
    fn madd(self, acc: Self::V, a: Self::V, b: Self::V) -> Self::V {
        self.add(acc, self.mul(a, b))
    }
}

/// Four scalars.
#[derive(Clone, Copy)]
pub(crate) struct Portable;

impl Simd for Portable {
    type V = [f64; 4];
    #[inline(always)]
    fn zero(self) -> [f64; 4] {
        [0.0; 4]
    }
    #[inline(always)]
    fn splat(self, x: f64) -> [f64; 4] {
        [x; 4]
    }
    #[inline(always)]
    fn load(self, s: &[f64]) -> [f64; 4] {
        [s[0], s[1], s[2], s[3]]
    }
    #[inline(always)]
    fn store(self, v: [f64; 4], s: &mut [f64]) {
        s[..4].copy_from_slice(&v);
    }
    #[inline(always)]
    fn add(self, a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
        [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]]
    }
    #[inline(always)]
    fn sub(self, a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
        [a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3]]
    }
    #[inline(always)]
    fn mul(self, a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
        [a[0] * b[0], a[1] * b[1], a[2] * b[2], a[3] * b[3]]
    }
    #[inline(always)]
    fn div(self, a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
        [a[0] / b[0], a[1] / b[1], a[2] / b[2], a[3] / b[3]]
    }
    #[inline(always)]
    fn hsum(self, v: [f64; 4]) -> f64 {
        (v[0] + v[2]) + (v[1] + v[3])
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::Avx2;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Simd;
    use std::arch::x86_64::*;

    /// AVX lanes; only [`Avx2::detect`] makes one, after checking the CPU.
    #[derive(Clone, Copy)]
    pub(crate) struct Avx2(());

    impl Avx2 {
        /// `Some` when the CPU supports AVX2.
        #[inline(always)]
        pub(crate) fn detect() -> Option<Self> {
            std::arch::is_x86_feature_detected!("avx2").then_some(Avx2(()))
        }
    }

    // SAFETY (every `unsafe` block below): an `Avx2` value exists only if `Avx2::detect`
    // found AVX2 on this CPU, so the AVX intrinsics can execute; the loads and stores go
    // through `&s[..4]` / `&mut s[..4]`, bounds-checked slices of four f64, so the unaligned
    // 32-byte accesses stay inside them.
    impl Simd for Avx2 {
        type V = __m256d;
        #[inline(always)]
        fn zero(self) -> __m256d {
            unsafe { _mm256_setzero_pd() }
        }
        #[inline(always)]
        fn splat(self, x: f64) -> __m256d {
            unsafe { _mm256_set1_pd(x) }
        }
        #[inline(always)]
        fn load(self, s: &[f64]) -> __m256d {
            let s = &s[..4];
            unsafe { _mm256_loadu_pd(s.as_ptr()) }
        }
        #[inline(always)]
        fn store(self, v: __m256d, s: &mut [f64]) {
            let s = &mut s[..4];
            unsafe { _mm256_storeu_pd(s.as_mut_ptr(), v) }
        }
        #[inline(always)]
        fn add(self, a: __m256d, b: __m256d) -> __m256d {
            unsafe { _mm256_add_pd(a, b) }
        }
        #[inline(always)]
        fn sub(self, a: __m256d, b: __m256d) -> __m256d {
            unsafe { _mm256_sub_pd(a, b) }
        }
        #[inline(always)]
        fn mul(self, a: __m256d, b: __m256d) -> __m256d {
            unsafe { _mm256_mul_pd(a, b) }
        }
        #[inline(always)]
        fn div(self, a: __m256d, b: __m256d) -> __m256d {
            unsafe { _mm256_div_pd(a, b) }
        }
        #[inline(always)]
        fn hsum(self, v: __m256d) -> f64 {
            unsafe {
                let s = _mm_add_pd(_mm256_castpd256_pd128(v), _mm256_extractf128_pd::<1>(v));
                _mm_cvtsd_f64(s) + _mm_cvtsd_f64(_mm_unpackhi_pd(s, s))
            }
        }
    }
}

/// Defines `$name(args) -> ret`, which runs the generic kernel `$generic(simd, args)` with
/// the best [`Simd`] of this CPU: with AVX2 through a `#[target_feature(enable = "avx2")]`
/// function, so that the intrinsics are compiled inline wherever the kernel is called from.
macro_rules! simd_kernel {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? = $generic:ident;) => {
        $(#[$m])*
        #[inline(always)]
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn avx2(s: $crate::gp::lanes::Avx2, $($a: $t),*) $(-> $r)? {
                    $generic(s, $($a),*)
                }
                if let Some(s) = $crate::gp::lanes::Avx2::detect() {
                    // SAFETY: `s` exists only because the CPU has AVX2 (`Avx2::detect`), the
                    // one requirement of calling a function compiled for it.
                    return unsafe { avx2(s, $($a),*) };
                }
            }
            $generic($crate::gp::lanes::Portable, $($a),*)
        }
    };
}
pub(crate) use simd_kernel;
