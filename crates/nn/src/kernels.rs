//! Inference kernels for the sampling hot paths of every model kind: `gemm` matmuls on preallocated row-major buffers
//! and vectorised elementwise passes.
//!
//! candle evaluates `exp`/SiLU one element at a time (about 2.7 ms per million floats), which would
//! dominate a sampler whose matmuls take a few ms; these passes use a branch-free `exp` that the
//! compiler vectorises under AVX2/AVX-512, chosen at run time.

/// `out (rows × n) (+)= x (rows × k) · w`, with `w` a `k × n` row-major matrix (the transpose of
/// candle's `Linear` layout, which gemm reads about 20% faster). With `accumulate` the product is
/// added to `out`, otherwise it replaces it.
pub fn matmul(x: &[f32], w: &[f32], out: &mut [f32], rows: usize, k: usize, n: usize, accumulate: bool) {
    matmul_parallel(x, w, out, rows, k, n, accumulate, gemm::Parallelism::None)
}

/// [`matmul`] on gemm's threads: for one large product (a batch of rows through one layer);
/// callers that already run on several threads use [`matmul`].
#[allow(clippy::too_many_arguments)]
pub fn matmul_parallel(
    x: &[f32],
    w: &[f32],
    out: &mut [f32],
    rows: usize,
    k: usize,
    n: usize,
    accumulate: bool,
    parallelism: gemm::Parallelism,
) {
    assert!(x.len() >= rows * k && w.len() == n * k && out.len() >= rows * n);
    if rows == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            out[..rows * n].fill(0.0);
        }
        return;
    }
    // SAFETY: the asserts above bound every index gemm touches: dst rows×n with row stride n, lhs
    // rows×k with row stride k, rhs k×n with row stride n.
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            1,
            n as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// Fills each of the `rows` rows of `out` (row length `bias.len()`) with `base_row + bias`, where
/// `base` is either one row per output row or absent.
pub fn fill_rows(out: &mut [f32], base: Option<&[f32]>, bias: &[f32], rows: usize) {
    let n = bias.len();
    for i in 0..rows {
        let dst = &mut out[i * n..(i + 1) * n];
        match base {
            Some(b) => {
                for ((d, &x), &c) in dst.iter_mut().zip(&b[i * n..(i + 1) * n]).zip(bias) {
                    *d = x + c;
                }
            }
            None => dst.copy_from_slice(bias),
        }
    }
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split in a part exact in f32 and a remainder (Cody–Waite), so that x − n ln 2 stays accurate.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
// exp overflows f32 above 88.7 and is subnormal below −87.3.
const EXP_MAX: f32 = 88.0;
const EXP_MIN: f32 = -87.0;
// 1.5 · 2^23: adding it rounds to the nearest integer, held in the low mantissa bits, without the
// float-to-int conversion that keeps loops from vectorising.
const ROUND_MAGIC: f32 = 12_582_912.0;

/// `exp(x)` to about 2e-7 relative error, branch-free so that loops over it vectorise.
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    let x = x.clamp(EXP_MIN, EXP_MAX);
    let t = x * LOG2E + ROUND_MAGIC;
    let n = t - ROUND_MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    // Taylor series of e^r to degree 7 on |r| ≤ ln2 / 2.
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2^n from the integer n in t's low bits: exponent field n + 127.
    let n_int = t.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    p * f32::from_bits(n_int.wrapping_add(127) << 23)
}

#[inline(always)]
fn silu_scalar(x: f32) -> f32 {
    x / (1.0 + exp_approx(-x))
}

/// Logistic sigmoid `1 / (1 + e^{−x})`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_approx(-x))
}

#[inline(always)]
fn silu_inplace_generic(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = silu_scalar(*v);
    }
}

// a = silu(h); h += bias (row-broadcast). One pass over h for the start of a residual block.
#[inline(always)]
fn silu_then_bias_generic(h: &mut [f32], a: &mut [f32], bias: &[f32]) {
    let n = bias.len();
    for (hr, ar) in h.chunks_exact_mut(n).zip(a.chunks_exact_mut(n)) {
        for ((hv, av), &b) in hr.iter_mut().zip(ar.iter_mut()).zip(bias) {
            *av = silu_scalar(*hv);
            *hv += b;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn silu_inplace_avx512(x: &mut [f32]) {
        super::silu_inplace_generic(x)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn silu_inplace_avx2(x: &mut [f32]) {
        super::silu_inplace_generic(x)
    }
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn silu_then_bias_avx512(h: &mut [f32], a: &mut [f32], bias: &[f32]) {
        super::silu_then_bias_generic(h, a, bias)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn silu_then_bias_avx2(h: &mut [f32], a: &mut [f32], bias: &[f32]) {
        super::silu_then_bias_generic(h, a, bias)
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Isa {
    Avx512,
    Avx2,
    Generic,
}

fn isa() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Isa::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return Isa::Avx2;
        }
    }
    Isa::Generic
}

/// `x ← silu(x)` elementwise.
pub fn silu_inplace(x: &mut [f32]) {
    match isa() {
        // SAFETY: the feature was detected at run time.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::silu_inplace_avx512(x) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::silu_inplace_avx2(x) },
        _ => silu_inplace_generic(x),
    }
}

/// `a ← silu(h)`, then `h ← h + bias` (bias broadcast over rows of length `bias.len()`).
pub fn silu_then_bias(h: &mut [f32], a: &mut [f32], bias: &[f32]) {
    match isa() {
        // SAFETY: the feature was detected at run time.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::silu_then_bias_avx512(h, a, bias) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::silu_then_bias_avx2(h, a, bias) },
        _ => silu_then_bias_generic(h, a, bias),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_approx_is_accurate() {
        let mut worst = 0.0f64;
        for i in -8000..=8000 {
            let x = i as f32 * 0.01;
            let rel = ((exp_approx(x) as f64) - (x as f64).exp()).abs() / (x as f64).exp();
            worst = worst.max(rel);
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
    }

    #[test]
    fn silu_passes_match_the_formula() {
        let h0: Vec<f32> = (0..37).map(|i| (i as f32 - 18.0) * 0.7).collect();
        let mut x = h0.clone();
        silu_inplace(&mut x);
        for (&v, &s) in h0.iter().zip(&x) {
            let want = v as f64 / (1.0 + (-v as f64).exp());
            assert!((s as f64 - want).abs() < 1e-5, "{v}: {s} vs {want}");
        }
        let (mut h, mut a) = (h0[..36].to_vec(), vec![0.0; 36]);
        silu_then_bias(&mut h, &mut a, &[1.0, 2.0, 3.0]);
        assert_eq!(&a[..], &x[..36]);
        assert_eq!(h[4], h0[4] + 2.0);
    }

    #[test]
    fn matmul_matches_naive() {
        let (rows, k, n) = (5, 3, 4);
        let x: Vec<f32> = (0..rows * k).map(|i| i as f32 * 0.5 - 2.0).collect();
        let w: Vec<f32> = (0..n * k).map(|i| (i as f32).sin()).collect();
        let mut out = vec![1.0; rows * n];
        matmul(&x, &w, &mut out, rows, k, n, true);
        for i in 0..rows {
            for j in 0..n {
                let want: f32 = 1.0 + (0..k).map(|d| x[i * k + d] * w[d * n + j]).sum::<f32>();
                assert!((out[i * n + j] - want).abs() < 1e-5);
            }
        }
    }
}
