//! Low-level building blocks shared by the MLP: a strided GEMM front-end to
//! `matrixmultiply`, vectorisable tanh and ReLU, and the per-column bias/row-sum loops.
//!
//! Why not nalgebra's own `gemm`: it only dispatches to `matrixmultiply` when *every*
//! dimension exceeds 5, so a 3-input first layer or a 1-output last layer falls back to a
//! column-by-column loop, and it has no way to multiply by a transpose without first
//! copying it. `matrixmultiply` takes arbitrary strides, so `Wᵀ·G` and `G·Aᵀ` are free.
//! Products with at most four output rows (value heads, small action means) skip
//! `matrixmultiply`, whose 8- or 16-row micro-tiles would mostly multiply padding.

use crate::Mat;

/// A read-only column-major matrix: `data[i + j·rows]` is entry `(i, j)`. With `trans`
/// set it stands for the transpose (same memory, strides swapped).
#[derive(Clone, Copy, Debug)]
pub(crate) struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    trans: bool,
}

impl<'a> MatRef<'a> {
    /// Panics unless `data.len() == rows · cols`.
    pub(crate) fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        assert_eq!(
            data.len(),
            rows * cols,
            "MatRef: {rows}×{cols} needs {} values",
            rows * cols
        );
        MatRef {
            data,
            rows,
            cols,
            trans: false,
        }
    }
    pub(crate) fn of(m: &'a Mat) -> Self {
        Self::new(m.as_slice(), m.nrows(), m.ncols())
    }
    /// The transpose (no copy).
    pub(crate) fn t(self) -> Self {
        MatRef {
            trans: !self.trans,
            ..self
        }
    }
    /// (rows, cols, row stride, column stride) of the matrix this stands for.
    fn layout(&self) -> (usize, usize, isize, isize) {
        if self.trans {
            (self.cols, self.rows, self.rows as isize, 1)
        } else {
            (self.rows, self.cols, 1, self.rows as isize)
        }
    }
}

/// `C ← α·A·B + β·C` for a dense column-major `c` of shape `c_rows × (c.len() / c_rows)`.
///
/// Panics if the shapes do not agree. When `beta == 0` the old contents of `c` are not
/// read.
pub(crate) fn gemm(alpha: f32, a: MatRef, b: MatRef, beta: f32, c: &mut [f32], c_rows: usize) {
    let (m, k, rsa, csa) = a.layout();
    let (kb, n, rsb, csb) = b.layout();
    assert_eq!(k, kb, "gemm: inner dimensions differ ({m}×{k} · {kb}×{n})");
    assert_eq!(c_rows, m, "gemm: output has {c_rows} rows, product has {m}");
    assert_eq!(
        c.len(),
        m * n,
        "gemm: output holds {} values, product {m}×{n}",
        c.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    // Few output rows (a value head, a low-dimensional action mean): matrixmultiply would
    // pad them to its 8- or 16-row micro-tile, so use dot products / axpys instead.
    if m <= SMALL_M && !a.trans && k > 0 {
        if !b.trans {
            scale_by_beta(c, beta);
            return small_m_nn(alpha, a, b, c);
        }
        scale_by_beta(c, beta);
        return small_m_nt(alpha, a, b, c);
    }
    // SAFETY: `a` and `b` are dense column-major buffers of exactly rows·cols values
    // (checked in `MatRef::new`), read with the strides of that layout or its transpose,
    // so every index `i·rs + j·cs` with `i < rows`, `j < cols` is in bounds; `c` was
    // checked just above. `c` is borrowed mutably and so cannot alias `a` or `b`; its
    // strides (1, m) with m ≥ 1 never make two elements alias.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            alpha,
            a.data.as_ptr(),
            rsa,
            csa,
            b.data.as_ptr(),
            rsb,
            csb,
            beta,
            c.as_mut_ptr(),
            1,
            m as isize,
        );
    }
}

/// Up to this many output rows, [`gemm`] avoids `matrixmultiply`.
const SMALL_M: usize = 4;

/// `c ← β·c` (with `β = 0` meaning "overwrite", whatever `c` held).
fn scale_by_beta(c: &mut [f32], beta: f32) {
    if beta == 0.0 {
        c.fill(0.0);
    } else if beta != 1.0 {
        for v in c.iter_mut() {
            *v *= beta;
        }
    }
}

/// `C += α·A·B` for a short, plain `A` (`m × k`, m ≤ [`SMALL_M`]) and a plain `B`:
/// one dot product of `A`'s row with each column of `B`.
fn small_m_nn(alpha: f32, a: MatRef, b: MatRef, c: &mut [f32]) {
    let (m, k) = (a.rows, a.cols);
    // A's rows, each made contiguous.
    let mut rows = vec![0.0f32; m * k];
    for (j, col) in a.data.chunks_exact(m).enumerate() {
        for (r, &v) in col.iter().enumerate() {
            rows[r * k + j] = v;
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            unsafe { small_m_nn_avx2_fma(alpha, &rows, k, b.data, c, m) };
            return;
        }
    }
    small_m_nn_body(alpha, &rows, k, b.data, c, m, |x, y, z| x * y + z);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn small_m_nn_avx2_fma(
    alpha: f32,
    rows: &[f32],
    k: usize,
    b: &[f32],
    c: &mut [f32],
    m: usize,
) {
    small_m_nn_body(alpha, rows, k, b, c, m, f32::mul_add);
}

#[inline(always)]
fn small_m_nn_body(
    alpha: f32,
    rows: &[f32],
    k: usize,
    b: &[f32],
    c: &mut [f32],
    m: usize,
    fma: impl Fn(f32, f32, f32) -> f32 + Copy,
) {
    for (bj, cj) in b.chunks_exact(k).zip(c.chunks_exact_mut(m)) {
        for (r, cr) in cj.iter_mut().enumerate() {
            *cr += alpha * dot(&rows[r * k..(r + 1) * k], bj, fma);
        }
    }
}

/// Σ x·y with 16 independent partial sums (so it vectorises), reduced pairwise.
#[inline(always)]
fn dot(x: &[f32], y: &[f32], fma: impl Fn(f32, f32, f32) -> f32 + Copy) -> f32 {
    const L: usize = 16;
    let mut acc = [0.0f32; L];
    let (xc, yc) = (x.chunks_exact(L), y.chunks_exact(L));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (xs, ys) in xc.zip(yc) {
        for l in 0..L {
            acc[l] = fma(xs[l], ys[l], acc[l]);
        }
    }
    for (l, (&xv, &yv)) in xr.iter().zip(yr).enumerate() {
        acc[l] = fma(xv, yv, acc[l]);
    }
    let mut width = L / 2;
    while width > 0 {
        for l in 0..width {
            acc[l] += acc[l + width];
        }
        width /= 2;
    }
    acc[0]
}

/// `C += α·A·Bᵀ` for a short, plain `A` (`m × k`, m ≤ [`SMALL_M`]) and `B` given as its
/// transpose (`b.data` is `n × k`, column-major): for each `j`, row `r` of `C` gains
/// `α·A[r, j]·(column j of that n × k matrix)`, accumulated row-major then scattered.
fn small_m_nt(alpha: f32, a: MatRef, b: MatRef, c: &mut [f32]) {
    let m = a.rows;
    let n = b.rows; // b stands for an (n × k)ᵀ, so its storage is n × k
    let mut acc = vec![0.0f32; m * n];
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            unsafe { small_m_nt_avx2_fma(a.data, b.data, &mut acc, m, n) };
            return scatter_rows(alpha, &acc, c, m, n);
        }
    }
    small_m_nt_body(a.data, b.data, &mut acc, m, n, |x, y, z| x * y + z);
    scatter_rows(alpha, &acc, c, m, n)
}

/// `c += α·acc`, with `acc` row-major and `c` column-major (both `m × n`).
fn scatter_rows(alpha: f32, acc: &[f32], c: &mut [f32], m: usize, n: usize) {
    debug_assert_eq!(acc.len(), m * n);
    for (j, cj) in c.chunks_exact_mut(m).enumerate() {
        for (r, cr) in cj.iter_mut().enumerate() {
            *cr += alpha * acc[r * n + j];
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn small_m_nt_avx2_fma(a: &[f32], b: &[f32], acc: &mut [f32], m: usize, n: usize) {
    small_m_nt_body(a, b, acc, m, n, f32::mul_add);
}

#[inline(always)]
fn small_m_nt_body(
    a: &[f32],
    b: &[f32],
    acc: &mut [f32],
    m: usize,
    n: usize,
    fma: impl Fn(f32, f32, f32) -> f32 + Copy,
) {
    for (aj, bj) in a.chunks_exact(m).zip(b.chunks_exact(n)) {
        for (r, &arj) in aj.iter().enumerate() {
            for (o, &v) in acc[r * n..(r + 1) * n].iter_mut().zip(bj) {
                *o = fma(arj, v, *o);
            }
        }
    }
}

/// [`gemm`] into a `Mat`.
pub(crate) fn gemm_mat(alpha: f32, a: MatRef, b: MatRef, beta: f32, c: &mut Mat) {
    let rows = c.nrows();
    gemm(alpha, a, b, beta, c.as_mut_slice(), rows);
}

/// Sets every column of the column-major `out` (`bias.len()` rows) to `bias`.
pub(crate) fn fill_columns(out: &mut [f32], bias: &[f32]) {
    if bias.is_empty() {
        return;
    }
    assert_eq!(out.len() % bias.len(), 0, "fill_columns: ragged output");
    for col in out.chunks_exact_mut(bias.len()) {
        col.copy_from_slice(bias);
    }
}

/// `acc[r] += Σ_j g[r, j]` (the bias gradient), for a column-major `g` with
/// `acc.len()` rows.
pub(crate) fn add_row_sums(g: &[f32], acc: &mut [f32]) {
    let rows = acc.len();
    if rows == 0 {
        return;
    }
    assert_eq!(g.len() % rows, 0, "add_row_sums: ragged input");
    for col in g.chunks_exact(rows) {
        for (a, &x) in acc.iter_mut().zip(col) {
            *a += x;
        }
    }
}

/// `d ← d ⊙ (1 − a²)`: back-propagation through tanh given its output `a`.
pub(crate) fn tanh_backward_inplace(d: &mut [f32], a: &[f32]) {
    assert_eq!(d.len(), a.len());
    for (d, &a) in d.iter_mut().zip(a) {
        *d *= 1.0 - a * a;
    }
}

/// In-place ReLU of every element: `x ← max(0, x)`, with NaN passed through (like
/// [`tanh_inplace`], so a poisoned input shows up in the output instead of vanishing
/// into a zero) and −0.0 kept as is.
///
/// Written as a compare-and-select, which the compiler turns into packed SSE2
/// instructions on any x86-64 (the loop is bound by memory traffic, so unlike tanh it
/// gains nothing from a separate AVX2 build). The result is exact, so it is the same on
/// every machine.
pub(crate) fn relu_inplace(xs: &mut [f32]) {
    for x in xs.iter_mut() {
        *x = if *x < 0.0 { 0.0 } else { *x };
    }
}

/// `d ← d ⊙ [a > 0]`: back-propagation through ReLU given its output `a`. The gradient
/// passes where the unit was active; at the kink (a = 0, whatever the sign of the
/// pre-activation) the subgradient 0 is used, as PyTorch does.
pub(crate) fn relu_backward_inplace(d: &mut [f32], a: &[f32]) {
    assert_eq!(d.len(), a.len());
    for (d, &a) in d.iter_mut().zip(a) {
        *d = if a > 0.0 { *d } else { 0.0 };
    }
}

/// In-place tanh of every element, via [`fast_tanh`].
///
/// On x86-64 CPUs with AVX2 and FMA the loop is compiled a second time with those
/// features (and fused multiply-adds in the polynomials) and picked at run time; the
/// portable version uses separate multiplies and adds. The two may differ in the last
/// bit, so results are reproducible on one kind of machine (as are `matrixmultiply`'s,
/// which also picks its kernel by CPU).
pub(crate) fn tanh_inplace(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            unsafe { tanh_inplace_avx2_fma(xs) };
            return;
        }
    }
    for x in xs.iter_mut() {
        *x = fast_tanh(*x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tanh_inplace_avx2_fma(xs: &mut [f32]) {
    for x in xs.iter_mut() {
        *x = tanh_rational(*x, f32::mul_add);
    }
}

/// tanh as a clamped rational function (Eigen's / XLA's single-precision approximation):
/// an odd degree-13 numerator over an even degree-6 denominator, with |x| clamped to
/// 7.905 (where the approximation has reached 1 to within f32 rounding). The absolute
/// error against the exact tanh is below 1e-6 everywhere (relative below 1e-6 for
/// |x| ≥ 1e-30, tested on the same sweeps) and the result is clamped to [−1, 1]; unlike libm's `tanhf` it is
/// branch-free, so the loop vectorises (≈ 20× faster). NaN propagates. It is monotone
/// only up to its error: the rational function wiggles by a few ulp (≤ 6e-7 absolute)
/// near |x| ≈ 7.8.
#[inline(always)]
pub(crate) fn fast_tanh(x: f32) -> f32 {
    tanh_rational(x, |a, b, c| a * b + c)
}

#[inline(always)]
fn tanh_rational(x: f32, fma: impl Fn(f32, f32, f32) -> f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_7e-3;
    const B4: f32 = 1.185_347e-4;
    const B6: f32 = 1.198_258_4e-6;
    // Comparisons written so that NaN falls through unchanged (and each one maps onto a
    // single min/max instruction).
    let c = if x > CLAMP { CLAMP } else { x };
    let c = if c < -CLAMP { -CLAMP } else { c };
    let x2 = c * c;
    let mut p = fma(x2, A13, A11);
    p = fma(x2, p, A9);
    p = fma(x2, p, A7);
    p = fma(x2, p, A5);
    p = fma(x2, p, A3);
    p = fma(x2, p, A1);
    p *= c;
    let mut q = fma(x2, B6, B4);
    q = fma(x2, q, B2);
    q = fma(x2, q, B0);
    let t = p / q;
    // The rational function overshoots ±1 by an ulp near the clamp; keep |tanh| ≤ 1 so
    // that tanh' = 1 − a² stays non-negative.
    let t = if t > 1.0 { 1.0 } else { t };
    if t < -1.0 {
        -1.0
    } else {
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both implementations (portable scalar and, where the CPU has it, AVX2+FMA) on `xs`.
    fn both(xs: &[f32]) -> [Vec<f32>; 2] {
        let scalar = xs.iter().map(|&x| fast_tanh(x)).collect();
        let mut vector = xs.to_vec();
        tanh_inplace(&mut vector);
        [scalar, vector]
    }

    #[test]
    fn fast_tanh_is_accurate_bounded_and_odd() {
        let n = 2_000_000;
        let xs: Vec<f32> = (0..=n)
            .map(|i| -12.0 + 24.0 * i as f32 / n as f32)
            .collect();
        let neg: Vec<f32> = xs.iter().map(|x| -x).collect();
        for (ts, tneg) in both(&xs).iter().zip(both(&neg)) {
            let mut max_err = 0.0f64;
            for ((&x, &t), &tn) in xs.iter().zip(ts).zip(&tneg) {
                max_err = max_err.max((t as f64 - (x as f64).tanh()).abs());
                assert!(t.abs() <= 1.0, "|tanh({x})| = {} > 1", t.abs());
                assert_eq!(tn, -t, "not odd at {x}");
            }
            assert!(max_err < 1e-6, "max abs error {max_err}");
        }
        // Relative accuracy, which the certifier's per-box error bound relies on: on the
        // whole sweep, and on a logarithmic one from 1e-30 to 12.
        for ts in both(&xs) {
            for (&x, &t) in xs.iter().zip(&ts) {
                let exact = (x as f64).tanh();
                assert!(
                    (t as f64 - exact).abs() <= 1e-6 * exact.abs(),
                    "relative error {} at {x}",
                    ((t as f64 - exact) / exact).abs()
                );
            }
        }
        let logs: Vec<f32> = (0..=200_000)
            .map(|i| 10f64.powf(-30.0 + 31.08 * i as f64 / 200_000.0) as f32)
            .collect();
        for ts in both(&logs) {
            for (&x, &t) in logs.iter().zip(&ts) {
                let exact = (x as f64).tanh();
                assert!(
                    (t as f64 - exact).abs() <= 1e-6 * exact,
                    "relative error {} at {x}",
                    ((t as f64 - exact) / exact).abs()
                );
            }
        }
        // Relative accuracy near zero.
        let small = [1e-30f32, 1e-8, 3e-4, 5e-4, 1e-3, 0.1];
        for ts in both(&small) {
            for (&x, &t) in small.iter().zip(&ts) {
                let exact = (x as f64).tanh();
                let rel = ((t as f64 - exact) / exact).abs();
                assert!(rel < 1e-6, "relative error {rel} at {x}");
            }
        }
        let special = [0.0, f32::INFINITY, f32::NEG_INFINITY, f32::NAN];
        for ts in both(&special) {
            assert_eq!(ts[0], 0.0);
            assert!(ts[1] > 0.999_999 && ts[2] < -0.999_999);
            assert!(ts[3].is_nan());
        }
    }

    #[test]
    fn fast_tanh_is_monotone_up_to_its_error() {
        // A 1e-5 grid on [0, 7.5], then every f32 in [7.5, 9] (around the clamp, where the
        // rational function wiggles most): never more than 1e-6 below the running
        // maximum. Oddness covers the negative half.
        let grid = (0..750_000).map(|i| i as f32 * 1e-5);
        let fine = std::iter::successors(Some(7.5f32), |x| Some(f32::from_bits(x.to_bits() + 1)))
            .take_while(|&x| x <= 9.0);
        let xs: Vec<f32> = grid.chain(fine).collect();
        for ts in both(&xs) {
            let mut running_max = 0.0f32;
            for (&x, &t) in xs.iter().zip(&ts) {
                running_max = running_max.max(t);
                assert!(
                    t >= running_max - 1e-6,
                    "drops at {x}: {running_max} -> {t}"
                );
            }
        }
    }

    #[test]
    fn tanh_implementations_agree() {
        let xs: Vec<f32> = (0..100_001).map(|i| (i as f32 - 50_000.0) * 2e-4).collect();
        let [a, b] = both(&xs);
        for ((x, a), b) in xs.iter().zip(a).zip(b) {
            assert!((a - b).abs() <= 1e-6, "at {x}: {a} vs {b}");
        }
    }

    #[test]
    fn relu_kernels() {
        let mut xs = vec![
            -2.0f32,
            -1e-30,
            -0.0,
            0.0,
            1e-30,
            3.5,
            f32::NAN,
            f32::INFINITY,
        ];
        xs.extend((0..37).map(|i| i as f32 - 18.0)); // past any vector width, ragged tail
        let want: Vec<f32> = xs.iter().map(|&x| if x < 0.0 { 0.0 } else { x }).collect();
        let mut got = xs.clone();
        relu_inplace(&mut got);
        for ((&x, &g), &w) in xs.iter().zip(&got).zip(&want) {
            assert!(g.to_bits() == w.to_bits(), "relu({x}) = {g}, want {w}");
        }
        assert!(got[6].is_nan());
        assert!(got[2].is_sign_negative(), "−0.0 is kept");
        let mut d = vec![1.5f32; got.len()];
        relu_backward_inplace(&mut d, &got);
        for (&dv, &a) in d.iter().zip(&got) {
            assert_eq!(dv, if a > 0.0 { 1.5 } else { 0.0 }, "at a = {a}");
        }
    }

    #[test]
    fn gemm_all_transpose_combinations() {
        let a = Mat::from_fn(4, 3, |i, j| (i * 3 + j) as f32 * 0.5 - 1.0);
        let b = Mat::from_fn(3, 5, |i, j| (i as f32 - j as f32) * 0.25);
        let want = &a * &b;
        let (at, bt) = (a.transpose(), b.transpose());
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let aa = if ta {
                MatRef::of(&at).t()
            } else {
                MatRef::of(&a)
            };
            let bb = if tb {
                MatRef::of(&bt).t()
            } else {
                MatRef::of(&b)
            };
            let mut c = Mat::from_element(4, 5, 1.0);
            gemm_mat(2.0, aa, bb, 1.0, &mut c);
            let expect = want.map(|v| 2.0 * v + 1.0);
            assert!((c - expect).abs().max() < 1e-5, "ta={ta} tb={tb}");
        }
        // beta = 0 ignores the old contents, even NaN.
        let mut c = Mat::from_element(4, 5, f32::NAN);
        gemm_mat(1.0, MatRef::of(&a), MatRef::of(&b), 0.0, &mut c);
        assert!((c - &want).abs().max() < 1e-5);
        // Empty inner dimension: C ← βC.
        let mut c = Mat::from_element(2, 2, 3.0);
        let (e1, e2) = (Mat::zeros(2, 0), Mat::zeros(0, 2));
        gemm_mat(1.0, MatRef::of(&e1), MatRef::of(&e2), 1.0, &mut c);
        assert_eq!(c, Mat::from_element(2, 2, 3.0));
    }

    /// The few-row paths against nalgebra's product, for every shape around the cut-off.
    #[test]
    fn gemm_small_m_paths() {
        for m in 1..=SMALL_M + 1 {
            for (k, n) in [(1usize, 1usize), (3, 7), (17, 5), (64, 33), (65, 2)] {
                let a = Mat::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 11) as f32 * 0.1 - 0.5);
                let b = Mat::from_fn(k, n, |i, j| ((i * 5 + j * 2) % 13) as f32 * 0.1 - 0.6);
                let want = &a * &b;
                let c0 = Mat::from_fn(m, n, |i, j| (i + j) as f32);
                let bt = b.transpose();
                for (bb, beta) in [
                    (MatRef::of(&b), 1.0),
                    (MatRef::of(&bt).t(), 1.0),
                    (MatRef::of(&b), 0.0),
                    (MatRef::of(&bt).t(), 0.5),
                ] {
                    let mut c = c0.clone();
                    gemm_mat(2.0, MatRef::of(&a), bb, beta, &mut c);
                    let expect = &want * 2.0 + &c0 * beta;
                    let err = (c - expect).abs().max();
                    assert!(err < 1e-4, "m={m} k={k} n={n} beta={beta}: error {err}");
                }
            }
        }
    }

    /// The portable (non-FMA) bodies, which CPUs with AVX2 + FMA never reach via `gemm`.
    #[test]
    fn small_m_portable_bodies() {
        let plain = |x: f32, y: f32, z: f32| x * y + z;
        let (m, k, n) = (2usize, 37usize, 5usize);
        let a = Mat::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 11) as f32 * 0.1 - 0.5);
        let b = Mat::from_fn(k, n, |i, j| ((i * 5 + j * 2) % 13) as f32 * 0.1 - 0.6);
        let want = &a * &b;
        let rows = a.transpose(); // row-major A: row r is contiguous
        let mut c = vec![0.0f32; m * n];
        small_m_nn_body(1.0, rows.as_slice(), k, b.as_slice(), &mut c, m, plain);
        assert!((Mat::from_vec(m, n, c) - &want).abs().max() < 1e-4);
        // C = A·Bᵀ with B stored as n × k.
        let bt = b.transpose();
        let mut acc = vec![0.0f32; m * n];
        small_m_nt_body(a.as_slice(), bt.as_slice(), &mut acc, m, n, plain);
        let mut c = vec![0.0f32; m * n];
        scatter_rows(1.0, &acc, &mut c, m, n);
        assert!((Mat::from_vec(m, n, c) - &want).abs().max() < 1e-4);
    }

    #[test]
    #[should_panic(expected = "inner dimensions")]
    fn gemm_rejects_mismatched_shapes() {
        let a = Mat::zeros(2, 3);
        let mut c = Mat::zeros(2, 2);
        gemm_mat(1.0, MatRef::of(&a), MatRef::of(&a), 0.0, &mut c);
    }
}
