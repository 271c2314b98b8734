//! Kernels for the sampling hot paths of every model kind and for hand-written training steps:
//! `gemm` matmuls on preallocated row-major buffers (plain and with either operand transposed)
//! and vectorised elementwise passes, SiLU's backward pass included.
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
    if zero_sized(out, rows, n, k, accumulate) {
        return;
    }
    // SAFETY: the asserts above bound every index gemm touches: dst rows×n with row stride n, lhs
    // rows×k with row stride k, rhs k×n with row stride n.
    unsafe { gemm_strided(rows, n, k, out, x, [1, k], w, [1, n], accumulate, parallelism) }
}

/// `out (rows × n) (+)= x (rows × k) · wᵀ`, with `w` an `n × k` row-major matrix: candle's
/// `Linear` layout, so that training reads the optimiser's host weights as they are.
#[allow(clippy::too_many_arguments)]
pub fn matmul_transposed_rhs(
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
    if zero_sized(out, rows, n, k, accumulate) {
        return;
    }
    // SAFETY: as in `matmul_parallel`; wᵀ's entry (i, j) is w[j k + i]: column stride k, row stride 1.
    unsafe { gemm_strided(rows, n, k, out, x, [1, k], w, [k, 1], accumulate, parallelism) }
}

/// `out (m × n) (+)= aᵀ · b` for `a` (`inner × m`) and `b` (`inner × n`), both row-major: the
/// weight gradient `dᵀ x` of a dense layer, summed over the `inner` rows of a batch.
#[allow(clippy::too_many_arguments)]
pub fn matmul_transposed_lhs(
    a: &[f32],
    b: &[f32],
    out: &mut [f32],
    inner: usize,
    m: usize,
    n: usize,
    accumulate: bool,
    parallelism: gemm::Parallelism,
) {
    assert!(a.len() >= inner * m && b.len() >= inner * n && out.len() >= m * n);
    if zero_sized(out, m, n, inner, accumulate) {
        return;
    }
    // SAFETY: as in `matmul_parallel`; aᵀ's entry (i, j) is a[j m + i]: column stride m, row stride 1.
    unsafe { gemm_strided(m, n, inner, out, a, [m, 1], b, [1, n], accumulate, parallelism) }
}

// Handles the shapes gemm does not; returns whether nothing is left to do.
fn zero_sized(out: &mut [f32], rows: usize, n: usize, k: usize, accumulate: bool) -> bool {
    if rows == 0 || n == 0 {
        return true;
    }
    if k == 0 {
        if !accumulate {
            out[..rows * n].fill(0.0);
        }
        return true;
    }
    false
}

/// `out (m × n, row stride n) (+)= lhs (m × k) · rhs (k × n)`, the operands given with their
/// `[column, row]` strides.
///
/// # Safety
/// Every entry the strides address must lie inside its slice.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_strided(
    m: usize,
    n: usize,
    k: usize,
    out: &mut [f32],
    lhs: &[f32],
    [lhs_cs, lhs_rs]: [usize; 2],
    rhs: &[f32],
    [rhs_cs, rhs_rs]: [usize; 2],
    accumulate: bool,
    parallelism: gemm::Parallelism,
) {
    gemm::gemm(
        m,
        n,
        k,
        out.as_mut_ptr(),
        1,
        n as isize,
        accumulate,
        lhs.as_ptr(),
        lhs_cs as isize,
        lhs_rs as isize,
        rhs.as_ptr(),
        rhs_cs as isize,
        rhs_rs as isize,
        1.0f32,
        1.0f32,
        false,
        false,
        false,
        parallelism,
    )
}

/// `out[j] (+)= Σ_i x[i, j]` over the rows of `x` (row length `out.len()`): a bias gradient.
pub fn column_sums(x: &[f32], out: &mut [f32], accumulate: bool) {
    if !accumulate {
        out.fill(0.0);
    }
    for row in x.chunks_exact(out.len().max(1)) {
        for (o, &v) in out.iter_mut().zip(row) {
            *o += v;
        }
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

// The derivative of silu: σ(x) (1 + x (1 − σ(x))).
#[inline(always)]
fn silu_derivative(x: f32) -> f32 {
    let s = sigmoid(x);
    s * (1.0 + x * (1.0 - s))
}

#[inline(always)]
fn silu_into_generic(src: &[f32], dst: &mut [f32]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        *d = silu_scalar(x);
    }
}

#[inline(always)]
fn silu_backward_generic(grad: &mut [f32], pre: &[f32]) {
    for (g, &x) in grad.iter_mut().zip(pre) {
        *g *= silu_derivative(x);
    }
}

#[inline(always)]
fn add_silu_backward_generic(acc: &mut [f32], grad: &[f32], pre: &[f32]) {
    for ((a, &g), &x) in acc.iter_mut().zip(grad).zip(pre) {
        *a += g * silu_derivative(x);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn silu_into_avx512(src: &[f32], dst: &mut [f32]) {
        super::silu_into_generic(src, dst)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn silu_into_avx2(src: &[f32], dst: &mut [f32]) {
        super::silu_into_generic(src, dst)
    }
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn silu_backward_avx512(grad: &mut [f32], pre: &[f32]) {
        super::silu_backward_generic(grad, pre)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn silu_backward_avx2(grad: &mut [f32], pre: &[f32]) {
        super::silu_backward_generic(grad, pre)
    }
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn add_silu_backward_avx512(acc: &mut [f32], grad: &[f32], pre: &[f32]) {
        super::add_silu_backward_generic(acc, grad, pre)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn add_silu_backward_avx2(acc: &mut [f32], grad: &[f32], pre: &[f32]) {
        super::add_silu_backward_generic(acc, grad, pre)
    }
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

/// `dst ← silu(src)` elementwise (the pre-activation `src` is kept for the backward pass).
pub fn silu_into(src: &[f32], dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len());
    match isa() {
        // SAFETY: the feature was detected at run time.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::silu_into_avx512(src, dst) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::silu_into_avx2(src, dst) },
        _ => silu_into_generic(src, dst),
    }
}

/// `grad ← grad · silu'(pre)` elementwise: back-propagates through `silu(pre)`.
pub fn silu_backward(grad: &mut [f32], pre: &[f32]) {
    assert_eq!(grad.len(), pre.len());
    match isa() {
        // SAFETY: the feature was detected at run time.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::silu_backward_avx512(grad, pre) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::silu_backward_avx2(grad, pre) },
        _ => silu_backward_generic(grad, pre),
    }
}

/// `acc ← acc + grad · silu'(pre)` elementwise: a residual stream's gradient plus the part that
/// flows back through `silu(pre)`.
pub fn add_silu_backward(acc: &mut [f32], grad: &[f32], pre: &[f32]) {
    assert!(acc.len() == grad.len() && acc.len() == pre.len());
    match isa() {
        // SAFETY: the feature was detected at run time.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::add_silu_backward_avx512(acc, grad, pre) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::add_silu_backward_avx2(acc, grad, pre) },
        _ => add_silu_backward_generic(acc, grad, pre),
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
    fn silu_backward_matches_finite_differences() {
        let pre: Vec<f32> = (0..41).map(|i| (i as f32 - 20.0) * 0.45).collect();
        let grad: Vec<f32> = (0..41).map(|i| (i as f32 * 0.3).cos()).collect();
        let silu = |x: f64| x / (1.0 + (-x).exp());
        let mut got = grad.clone();
        silu_backward(&mut got, &pre);
        let mut acc = vec![0.5f32; 41];
        add_silu_backward(&mut acc, &grad, &pre);
        for i in 0..41 {
            let x = pre[i] as f64;
            let want = grad[i] as f64 * (silu(x + 1e-5) - silu(x - 1e-5)) / 2e-5;
            // The central difference in f64 is exact to about 1e-10; exp_approx adds ~1e-7 relative.
            assert!((got[i] as f64 - want).abs() < 1e-5 * (1.0 + want.abs()), "{x}: {} vs {want}", got[i]);
            assert!((acc[i] as f64 - 0.5 - want).abs() < 1e-5 * (1.0 + want.abs()));
        }
        let mut out = vec![0.0; 41];
        silu_into(&pre, &mut out);
        let mut inplace = pre.clone();
        silu_inplace(&mut inplace);
        assert_eq!(out, inplace);
    }

    #[test]
    fn transposed_matmuls_and_column_sums_match_naive() {
        let (rows, k, n) = (6, 5, 3);
        let x: Vec<f32> = (0..rows * k).map(|i| (i as f32 * 0.7).sin()).collect();
        // n × k, candle's layout.
        let w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.3).cos()).collect();
        let mut out = vec![0.0; rows * n];
        matmul_transposed_rhs(&x, &w, &mut out, rows, k, n, false, gemm::Parallelism::None);
        for i in 0..rows {
            for j in 0..n {
                let want: f32 = (0..k).map(|d| x[i * k + d] * w[j * k + d]).sum();
                assert!((out[i * n + j] - want).abs() < 1e-5);
            }
        }
        // xᵀ · out: k × n.
        let mut grad = vec![1.0; k * n];
        matmul_transposed_lhs(&x, &out, &mut grad, rows, k, n, true, gemm::Parallelism::None);
        for a in 0..k {
            for b in 0..n {
                let want: f32 = 1.0 + (0..rows).map(|i| x[i * k + a] * out[i * n + b]).sum::<f32>();
                assert!((grad[a * n + b] - want).abs() < 1e-5);
            }
        }
        let mut sums = vec![0.0; n];
        column_sums(&out, &mut sums, false);
        for (j, s) in sums.iter().enumerate() {
            let want: f32 = (0..rows).map(|i| out[i * n + j]).sum();
            assert!((s - want).abs() < 1e-5);
        }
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
