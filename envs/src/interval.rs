//! Interval arithmetic with outward rounding, and first-order interval "slopes".
//!
//! Sound certification needs, for every box X of states, an enclosure of the closed
//! loop's step F(X) and of how F varies over X. [`Iv`] is a closed interval of reals
//! whose every operation rounds outward (the result is computed in f64 round-to-nearest
//! and then widened by one ulp on each side with `next_down`/`next_up`), so it always
//! holds the exact real result. libm's `sin`, `cos`, `tan` and `tanh` are not correctly
//! rounded; their results are widened by [`LIBM_SLACK`] (relative) on top, well above
//! glibc's documented error of at most 2 ulps for these functions.
//!
//! [`Tv`] carries a value enclosure together with an enclosure of the *slopes* of the
//! value with respect to the box's coordinates: for any two points x, c of the box,
//! f(x) − f(c) = Σ_k s_k·(x_k − c_k) with every s_k in `g[k]`. Slopes compose by the
//! chain rule like derivatives, and they also exist for the clips the simulators use
//! (a clip's slope lies in [0, 1]), so the mean-value form f(X) ⊆ f(c) + Σ g_k·(X_k − c_k)
//! stays valid for piecewise-smooth steps. Its excess shrinks with the square of the box
//! width, which plain interval evaluation does not.

// The operations are methods named add, sub, mul, neg on purpose (each rounds outward;
// no operator overloading hides that), and NaN bounds mean "unknown", so `!(lo > hi)`
// is the intended test.
#![allow(clippy::should_implement_trait, clippy::neg_cmp_op_on_partial_ord)]

/// Relative widening for libm's transcendental functions (≈ 4.5 ulp at 1).
pub const LIBM_SLACK: f64 = 1e-15;

/// Largest number of box coordinates a [`Tv`] carries slopes for (state dimensions plus
/// any perturbation coordinates).
pub const MAX_DIM: usize = 16;

/// A closed interval [lo, hi] of reals. Empty intervals are not represented; NaN bounds
/// mean "unknown" and make every comparison that proves something fail.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Iv {
    pub lo: f64,
    pub hi: f64,
}

#[inline]
fn down(x: f64) -> f64 {
    x.next_down()
}
#[inline]
fn up(x: f64) -> f64 {
    x.next_up()
}

impl Iv {
    pub const ZERO: Iv = Iv { lo: 0.0, hi: 0.0 };
    pub const ENTIRE: Iv = Iv {
        lo: f64::NEG_INFINITY,
        hi: f64::INFINITY,
    };
    #[inline]
    pub fn new(lo: f64, hi: f64) -> Self {
        debug_assert!(!(lo > hi), "Iv::new({lo}, {hi})");
        Self { lo, hi }
    }
    /// The degenerate interval [x, x] (exact: x is a real number).
    #[inline]
    pub fn point(x: f64) -> Self {
        Self { lo: x, hi: x }
    }
    /// [x − r, x + r], rounded outward.
    #[inline]
    pub fn mid_rad(x: f64, r: f64) -> Self {
        Self {
            lo: down(x - r),
            hi: up(x + r),
        }
    }
    #[inline]
    pub fn mid(self) -> f64 {
        0.5 * self.lo + 0.5 * self.hi
    }
    #[inline]
    pub fn width(self) -> f64 {
        self.hi - self.lo
    }
    /// Largest |x| over the interval.
    #[inline]
    pub fn mag(self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }
    /// Smallest |x| over the interval.
    #[inline]
    pub fn mig(self) -> f64 {
        if self.lo <= 0.0 && self.hi >= 0.0 {
            0.0
        } else {
            self.lo.abs().min(self.hi.abs())
        }
    }
    #[inline]
    pub fn contains(self, x: f64) -> bool {
        self.lo <= x && x <= self.hi
    }
    #[inline]
    pub fn is_finite(self) -> bool {
        self.lo.is_finite() && self.hi.is_finite()
    }
    #[inline]
    pub fn hull(self, o: Iv) -> Iv {
        Iv::new(self.lo.min(o.lo), self.hi.max(o.hi))
    }
    /// The intersection, or `self` if they do not meet (which cannot happen for two
    /// enclosures of the same quantity, but rounding in a caller's bug must not make an
    /// empty interval look like a proof).
    #[inline]
    pub fn meet(self, o: Iv) -> Iv {
        let (lo, hi) = (self.lo.max(o.lo), self.hi.min(o.hi));
        if lo <= hi {
            Iv::new(lo, hi)
        } else {
            self.hull(o)
        }
    }
    /// Widens by `r` ≥ 0 on both sides.
    #[inline]
    pub fn widen(self, r: f64) -> Iv {
        Iv::new(down(self.lo - r), up(self.hi + r))
    }
    #[inline]
    pub fn add(self, o: Iv) -> Iv {
        Iv::new(down(self.lo + o.lo), up(self.hi + o.hi))
    }
    #[inline]
    pub fn sub(self, o: Iv) -> Iv {
        Iv::new(down(self.lo - o.hi), up(self.hi - o.lo))
    }
    #[inline]
    pub fn neg(self) -> Iv {
        Iv::new(-self.hi, -self.lo)
    }
    #[inline]
    pub fn mul(self, o: Iv) -> Iv {
        let (a, b, c, d) = (
            self.lo * o.lo,
            self.lo * o.hi,
            self.hi * o.lo,
            self.hi * o.hi,
        );
        // 0·∞ is NaN: treat it as 0 (the interval product's convention).
        let f = |x: f64| if x.is_nan() { 0.0 } else { x };
        let (a, b, c, d) = (f(a), f(b), f(c), f(d));
        Iv::new(down(a.min(b).min(c).min(d)), up(a.max(b).max(c).max(d)))
    }
    /// Times the real number `k` (exact input).
    #[inline]
    pub fn scale(self, k: f64) -> Iv {
        if k >= 0.0 {
            Iv::new(down(self.lo * k), up(self.hi * k))
        } else {
            Iv::new(down(self.hi * k), up(self.lo * k))
        }
    }
    #[inline]
    pub fn add_scalar(self, k: f64) -> Iv {
        Iv::new(down(self.lo + k), up(self.hi + k))
    }
    pub fn sqr(self) -> Iv {
        let (a, b) = (self.mig(), self.mag());
        Iv::new(down(a * a).max(0.0), up(b * b))
    }
    /// [max(lo, l), max(hi, l)] style clamp of the value into [l, h].
    #[inline]
    pub fn clamp(self, l: f64, h: f64) -> Iv {
        Iv::new(self.lo.clamp(l, h), self.hi.clamp(l, h))
    }
    fn widen_libm(lo: f64, hi: f64) -> Iv {
        Iv::new(
            down(lo - lo.abs() * LIBM_SLACK - f64::MIN_POSITIVE),
            up(hi + hi.abs() * LIBM_SLACK + f64::MIN_POSITIVE),
        )
    }
    pub fn tanh(self) -> Iv {
        if self.lo == self.hi {
            let t = self.lo.tanh();
            return Self::widen_libm(t, t).clamp(-1.0, 1.0);
        }
        Self::widen_libm(self.lo.tanh(), self.hi.tanh()).clamp(-1.0, 1.0)
    }
    /// The range of tanh' = 1 − tanh² over the interval.
    pub fn tanh_slope(self) -> Iv {
        Self::tanh_slope_of(self, self.tanh())
    }
    /// As [`Iv::tanh_slope`], given an enclosure `t` of tanh over `self`.
    pub fn tanh_slope_of(self, t: Iv) -> Iv {
        let big = t.mag();
        // The smallest |tanh| is at the point of the interval nearest 0.
        let small = if self.lo <= 0.0 && self.hi >= 0.0 {
            0.0
        } else {
            t.mig()
        };
        Iv::new(
            down(1.0 - up(big * big)).max(0.0),
            up(1.0 - down(small * small)).min(1.0),
        )
    }
    /// tan over an interval inside [−π/2, π/2] as f64 numbers (`FRAC_PI_2` lies below the
    /// real π/2, so every such f64 is strictly inside the branch where tan is finite and
    /// increasing): the endpoint values, widened as libm's. Any other interval may hold
    /// a pole, so its enclosure is the whole line.
    pub fn tan(self) -> Iv {
        use std::f64::consts::FRAC_PI_2;
        if !(self.lo >= -FRAC_PI_2 && self.hi <= FRAC_PI_2) {
            return Iv::ENTIRE;
        }
        Self::widen_libm(self.lo.tan(), self.hi.tan())
    }
    /// The range of tan' = 1 + tan² over the interval.
    pub fn tan_slope(self) -> Iv {
        self.tan().sqr().add_scalar(1.0)
    }
    /// sin over the interval: the endpoint values, and ±1 where a crest or trough of
    /// sin (π/2 + kπ) may lie inside (tested with a margin, so an extremum near an
    /// endpoint is never missed).
    pub fn sin(self) -> Iv {
        self.trig(0.0)
    }
    pub fn cos(self) -> Iv {
        // cos x = sin(x + π/2); the shift is handled in the crest test, the values by libm.
        self.trig(std::f64::consts::FRAC_PI_2)
    }
    fn trig(self, shift: f64) -> Iv {
        use std::f64::consts::{FRAC_PI_2, PI};
        if !self.is_finite() || self.hi - self.lo >= 2.0 * PI {
            return Iv::new(-1.0, 1.0);
        }
        let f = |x: f64| if shift == 0.0 { x.sin() } else { x.cos() };
        let (a, b) = (f(self.lo), f(self.hi));
        let (mut lo, mut hi) = (a.min(b), a.max(b));
        // Crests of sin(x + shift) at x = π/2 − shift + 2kπ, troughs at −π/2 − shift + 2kπ.
        let margin = 1e-9 * (1.0 + self.lo.abs().max(self.hi.abs()));
        let hits = |base: f64| {
            let k0 = ((self.lo - margin - base) / (2.0 * PI)).ceil();
            base + k0 * 2.0 * PI <= self.hi + margin
        };
        if hits(FRAC_PI_2 - shift) {
            hi = 1.0;
        }
        if hits(-FRAC_PI_2 - shift) {
            lo = -1.0;
        }
        Self::widen_libm(lo, hi).clamp(-1.0, 1.0)
    }
}

/// A value enclosure with slope enclosures with respect to `n` box coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tv {
    pub v: Iv,
    pub g: [Iv; MAX_DIM],
    pub n: usize,
}

impl Tv {
    /// A quantity that does not vary over the box.
    pub fn constant(v: Iv, n: usize) -> Self {
        Self {
            v,
            g: [Iv::ZERO; MAX_DIM],
            n,
        }
    }
    /// Coordinate `k` of an `n`-dimensional box: slope 1 along itself.
    pub fn coordinate(v: Iv, k: usize, n: usize) -> Self {
        let mut t = Self::constant(v, n);
        t.g[k] = Iv::point(1.0);
        t
    }
    /// The box `lo..hi` as `n` coordinates.
    pub fn box_coordinates(lo: &[f64], hi: &[f64]) -> Vec<Tv> {
        let n = lo.len();
        (0..n)
            .map(|k| Tv::coordinate(Iv::new(lo[k], hi[k]), k, n))
            .collect()
    }
    #[inline]
    fn map(self, v: Iv, slope: Iv) -> Tv {
        let mut out = Tv::constant(v, self.n);
        for k in 0..self.n {
            out.g[k] = self.g[k].mul(slope);
        }
        out
    }
    pub fn add(self, o: Tv) -> Tv {
        let mut out = Tv::constant(self.v.add(o.v), self.n);
        for k in 0..self.n {
            out.g[k] = self.g[k].add(o.g[k]);
        }
        out
    }
    pub fn sub(self, o: Tv) -> Tv {
        let mut out = Tv::constant(self.v.sub(o.v), self.n);
        for k in 0..self.n {
            out.g[k] = self.g[k].sub(o.g[k]);
        }
        out
    }
    /// Product rule for slopes: uv(x) − uv(c) = u(x)·(v(x) − v(c)) + v(c)·(u(x) − u(c)).
    pub fn mul(self, o: Tv) -> Tv {
        let mut out = Tv::constant(self.v.mul(o.v), self.n);
        for k in 0..self.n {
            out.g[k] = self.v.mul(o.g[k]).add(o.v.mul(self.g[k]));
        }
        out
    }
    pub fn scale(self, k: f64) -> Tv {
        let mut out = Tv::constant(self.v.scale(k), self.n);
        for i in 0..self.n {
            out.g[i] = self.g[i].scale(k);
        }
        out
    }
    pub fn add_scalar(self, k: f64) -> Tv {
        let mut out = self;
        out.v = self.v.add_scalar(k);
        out
    }
    pub fn sin(self) -> Tv {
        self.map(self.v.sin(), self.v.cos())
    }
    pub fn cos(self) -> Tv {
        self.map(self.v.cos(), self.v.sin().neg())
    }
    pub fn tanh(self) -> Tv {
        self.map(self.v.tanh(), self.v.tanh_slope())
    }
    /// tan, finite only for values inside [−π/2, π/2] (see [`Iv::tan`]).
    pub fn tan(self) -> Tv {
        let t = self.v.tan();
        self.map(t, t.sqr().add_scalar(1.0))
    }
    pub fn sqr(self) -> Tv {
        self.map(self.v.sqr(), self.v.scale(2.0))
    }
    /// clip(x, l, h): slope 1 where the whole value interval is inside, 0 where it is
    /// wholly outside, [0, 1] where it straddles a limit.
    pub fn clamp(self, l: f64, h: f64) -> Tv {
        let slope = if self.v.lo >= l && self.v.hi <= h {
            Iv::point(1.0)
        } else if self.v.hi <= l || self.v.lo >= h {
            Iv::ZERO
        } else {
            Iv::new(0.0, 1.0)
        };
        self.map(self.v.clamp(l, h), slope)
    }
    /// |x|: slope in [−1, 1] where the value straddles 0.
    pub fn abs(self) -> Tv {
        if self.v.lo >= 0.0 {
            self
        } else if self.v.hi <= 0.0 {
            self.scale(-1.0)
        } else {
            self.map(Iv::new(0.0, self.v.mag()), Iv::new(-1.0, 1.0))
        }
    }
    /// Widens the value (a bounded perturbation that does not depend smoothly on the
    /// box, such as a rounding error), keeping the slopes of the unperturbed quantity.
    pub fn widen(self, r: f64) -> Tv {
        let mut out = self;
        out.v = self.v.widen(r);
        out
    }
    /// The mean-value enclosure f(c) + Σ g_k·(X_k − c_k) met with the plain value
    /// enclosure, given f's enclosure `at_c` at the point c (usually the box centre).
    pub fn mean_value(self, at_c: Iv, x: &[Iv], c: &[f64]) -> Iv {
        let mut acc = at_c;
        for k in 0..self.n {
            acc = acc.add(self.g[k].mul(x[k].sub(Iv::point(c[k]))));
        }
        acc.meet(self.v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The exact real sum of two f64 is s + e (TwoSum): the interval must hold it.
    #[test]
    fn addition_rounds_outward() {
        let (a, b) = (0.1f64, 0.2f64);
        let s = a + b;
        let bb = s - a;
        let e = (a - (s - bb)) + (b - bb);
        let iv = Iv::point(a).add(Iv::point(b));
        assert!(e != 0.0, "0.1 + 0.2 is inexact in f64");
        if e > 0.0 {
            assert!(iv.hi > s);
        } else {
            assert!(iv.lo < s);
        }
        assert!(iv.lo < iv.hi);
    }

    /// The exact product of two f64 is p + e (FMA gives e exactly).
    #[test]
    fn multiplication_rounds_outward() {
        let (a, b) = (1.0f64 / 3.0, 3.0f64.sqrt());
        let p = a * b;
        let e = a.mul_add(b, -p);
        let iv = Iv::point(a).mul(Iv::point(b));
        assert!(e != 0.0);
        assert!(iv.lo <= p && p <= iv.hi);
        assert!(if e > 0.0 { iv.hi > p } else { iv.lo < p });
    }

    #[test]
    fn trig_and_tanh_enclose_dense_samples() {
        let mut seed = 1u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..2000 {
            let a = (rnd() - 0.5) * 20.0;
            let w = rnd() * rnd() * 7.0;
            let x = Iv::new(a, a + w);
            let (s, c, t) = (x.sin(), x.cos(), x.tanh());
            let ts = x.tanh_slope();
            for i in 0..=200 {
                let p = (a + w * i as f64 / 200.0).min(x.hi);
                assert!(s.contains(p.sin()), "sin {x:?} at {p}");
                assert!(c.contains(p.cos()), "cos {x:?} at {p}");
                assert!(t.contains(p.tanh()), "tanh {x:?} at {p}");
                assert!(ts.contains(1.0 - p.tanh().powi(2)), "tanh' {x:?} at {p}");
            }
        }
    }

    /// tan and tan' on dense samples of intervals inside the branch (−π/2, π/2), and the
    /// whole line for any interval reaching past it.
    #[test]
    fn tan_encloses_dense_samples_and_gives_up_at_the_poles() {
        use std::f64::consts::FRAC_PI_2;
        let mut seed = 3u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..2000 {
            let a = (rnd() - 0.5) * 2.0 * FRAC_PI_2;
            let w = (rnd() * rnd() * 2.0).min(FRAC_PI_2 - a);
            let x = Iv::new(a, a + w);
            let (t, ts) = (x.tan(), x.tan_slope());
            assert!(t.is_finite(), "{x:?}");
            for i in 0..=200 {
                let p = (a + w * i as f64 / 200.0).min(x.hi);
                assert!(t.contains(p.tan()), "tan {x:?} at {p}");
                assert!(ts.contains(1.0 + p.tan().powi(2)), "tan' {x:?} at {p}");
            }
        }
        for x in [
            Iv::new(1.5, 1.6),
            Iv::new(-1.6, 0.0),
            Iv::new(3.0, 3.1),
            Iv::new(FRAC_PI_2, FRAC_PI_2.next_up()),
            Iv::new(0.0, f64::NAN),
        ] {
            assert_eq!(x.tan(), Iv::ENTIRE, "{x:?}");
        }
    }

    include!("interval_exact_cases.rs");

    fn f(bits: u64) -> f64 {
        f64::from_bits(bits)
    }

    /// `got`, the enclosure `what` of `x`, contains the exact bracket `[lo, hi]` (bits).
    fn assert_encloses(what: &str, x: Iv, got: Iv, lo: u64, hi: u64) {
        assert!(
            got.lo <= f(lo) && f(hi) <= got.hi,
            "{what} {x:?} = {got:?} misses [{:e}, {:e}]",
            f(lo),
            f(hi)
        );
    }

    /// Exact brackets (from 300-bit arithmetic) of sin and cos over intervals at, next to
    /// and around the f64 neighbours of kπ/2 (k up to 10⁶), where a crest or a zero is
    /// a fraction of an ulp away, and of tiny and subnormal arguments.
    #[test]
    fn trig_encloses_exact_ranges_near_multiples_of_half_pi() {
        for c in TRIG_CASES {
            let x = Iv::new(f(c[0]), f(c[1]));
            assert_encloses("sin", x, x.sin(), c[2], c[3]);
            assert_encloses("cos", x, x.cos(), c[4], c[5]);
        }
    }

    /// Exact brackets of tanh and of tanh' = 1 − tanh² near 0 (down to subnormals, where
    /// tanh x rounds to x but lies below it), across 0, and where tanh saturates.
    #[test]
    fn tanh_encloses_exact_ranges_near_zero_and_at_saturation() {
        for c in TANH_CASES {
            let x = Iv::new(f(c[0]), f(c[1]));
            assert_encloses("tanh", x, x.tanh(), c[2], c[3]);
            assert_encloses("tanh'", x, x.tanh_slope(), c[4], c[5]);
        }
    }

    /// Exact brackets of tan and tan' = 1 + tan² near 0 (down to subnormals, where tan x
    /// rounds to x but lies above it), across 0, around ±0.5 and next to the poles.
    #[test]
    fn tan_encloses_exact_ranges_near_zero_and_near_the_poles() {
        for c in TAN_CASES {
            let x = Iv::new(f(c[0]), f(c[1]));
            assert_encloses("tan", x, x.tan(), c[2], c[3]);
            assert_encloses("tan'", x, x.tan_slope(), c[4], c[5]);
        }
    }

    /// The exact sum a + b as s + e (TwoSum), for finite s.
    fn two_sum(a: f64, b: f64) -> (f64, f64) {
        let s = a + b;
        let bb = s - a;
        (s, (a - (s - bb)) + (b - bb))
    }

    /// The exact product as p + e (FMA; e's sign is exact unless it underflows to 0).
    fn two_prod(a: f64, b: f64) -> (f64, f64) {
        let p = a * b;
        (p, a.mul_add(b, -p))
    }

    /// `lo` is at most the real number p + e.
    fn below(lo: f64, (p, e): (f64, f64)) -> bool {
        if p == f64::INFINITY {
            return lo <= f64::MAX;
        }
        if p == f64::NEG_INFINITY {
            return lo == f64::NEG_INFINITY;
        }
        lo < p || lo == p && e >= 0.0
    }

    /// `hi` is at least the real number p + e.
    fn above(hi: f64, (p, e): (f64, f64)) -> bool {
        if p == f64::NEG_INFINITY {
            return hi >= -f64::MAX;
        }
        if p == f64::INFINITY {
            return hi == f64::INFINITY;
        }
        hi > p || hi == p && e <= 0.0
    }

    const ADVERSARIAL: &[f64] = &[
        0.0,
        1.0,
        -1.0,
        0.1,
        -0.2,
        0.3,
        1.0 / 3.0,
        -2.0 / 3.0,
        1.0 + f64::EPSILON,
        1.0 - f64::EPSILON / 2.0,
        1.7320508075688772,
        std::f64::consts::PI,
        1e16,
        -1e16 - 2.0,
        9007199254740993.0,
        123456789.12345679,
        1e-300,
        -5e-324,
        f64::MIN_POSITIVE,
        1.5e-308,
        1e154,
        -1.3407807929942596e154,
        1e300,
        f64::MAX,
        -f64::MAX,
    ];

    /// Every arithmetic operation, on points and on intervals of adversarial f64s
    /// (cancellation, ties, subnormals, overflow), holds the exact real result.
    #[test]
    fn arithmetic_holds_exact_results_for_adversarial_inputs() {
        let adv = ADVERSARIAL;
        for &a in adv {
            for &b in adv {
                let (pa, pb) = (Iv::point(a), Iv::point(b));
                let sum = two_sum(a, b);
                let dif = two_sum(a, -b);
                let prod = two_prod(a, b);
                let ok = |iv: Iv, exact: (f64, f64)| below(iv.lo, exact) && above(iv.hi, exact);
                if sum.0.is_finite() {
                    assert!(ok(pa.add(pb), sum), "{a} + {b}");
                    assert!(ok(pa.add_scalar(b), sum), "{a} + {b}");
                }
                if dif.0.is_finite() {
                    assert!(ok(pa.sub(pb), dif), "{a} − {b}: {:?}", pa.sub(pb));
                    assert!(ok(pa.widen(b.abs()), two_sum(a, -b.abs())), "{a} ± {b}");
                }
                assert!(ok(pa.mul(pb), prod), "{a} · {b}: {:?}", pa.mul(pb));
                assert!(
                    ok(pa.scale(b), prod),
                    "{a} scaled by {b}: {:?}",
                    pa.scale(b)
                );
                assert!(ok(pa.sqr(), two_prod(a, a)), "{a}²: {:?}", pa.sqr());
                // Intervals: [a, b] − [c, d] = [a − d, b − c], k·[a, b], [a, b]².
                let x = Iv::new(a.min(b), a.max(b));
                for &c in adv {
                    for &d in adv.iter().step_by(3) {
                        let y = Iv::new(c.min(d), c.max(d));
                        let (l, h) = (two_sum(x.lo, -y.hi), two_sum(x.hi, -y.lo));
                        let z = x.sub(y);
                        if l.0.is_finite() {
                            assert!(below(z.lo, l), "{x:?} − {y:?} = {z:?}");
                        }
                        if h.0.is_finite() {
                            assert!(above(z.hi, h), "{x:?} − {y:?} = {z:?}");
                        }
                    }
                    let z = x.scale(c);
                    let (e1, e2) = (two_prod(x.lo, c), two_prod(x.hi, c));
                    let (l, h) = if c >= 0.0 { (e1, e2) } else { (e2, e1) };
                    assert!(below(z.lo, l) && above(z.hi, h), "{c}·{x:?} = {z:?}");
                }
                let s = x.sqr();
                if x.lo <= 0.0 && 0.0 <= x.hi {
                    assert!(s.lo <= 0.0, "{x:?}² = {s:?}");
                } else {
                    let m = if x.lo > 0.0 { x.lo } else { x.hi };
                    assert!(below(s.lo, two_prod(m, m)), "{x:?}² = {s:?}");
                }
                let m = if x.lo.abs() > x.hi.abs() { x.lo } else { x.hi };
                assert!(above(s.hi, two_prod(m, m)), "{x:?}² = {s:?}");
            }
        }
    }

    /// tan's slopes, through a product: f(x, y) = tan(x·y) + tan(x) over boxes reaching
    /// from near 0 to near the poles, and a narrow one.
    #[test]
    fn tan_slopes_satisfy_the_mean_value_form() {
        let f = |x: f64, y: f64| (x * y).tan() + x.tan();
        let tf = |b: &[Tv]| b[0].mul(b[1]).tan().add(b[0].tan());
        for (lo, hi) in [
            ([0.1, -0.4], [0.5, 0.3]),
            ([-0.5, 0.5], [0.5, 1.0]),
            ([1.2, 0.9], [1.5, 1.04]),
            // Narrow, so that the slopes are nearly the derivatives.
            ([0.3, 0.5], [0.3001, 0.5001]),
        ] {
            let t = tf(&Tv::box_coordinates(&lo, &hi));
            let c = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
            let tc = tf(&Tv::box_coordinates(&c, &c));
            let xs = [Iv::new(lo[0], hi[0]), Iv::new(lo[1], hi[1])];
            let mv = t.mean_value(tc.v, &xs, &c);
            for i in 0..=50 {
                for j in 0..=50 {
                    let x = lo[0] + (hi[0] - lo[0]) * i as f64 / 50.0;
                    let y = lo[1] + (hi[1] - lo[1]) * j as f64 / 50.0;
                    let v = f(x, y);
                    assert!(t.v.contains(v) && mv.contains(v), "{v} at ({x}, {y})");
                    let s = t.g[0]
                        .mul(Iv::point(x - c[0]))
                        .add(t.g[1].mul(Iv::point(y - c[1])));
                    assert!(s.widen(1e-9).contains(v - f(c[0], c[1])), "({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn slopes_satisfy_the_mean_value_form() {
        // f(x, y) = clip(sin(x)·y + tanh(3x), −0.5, 0.7) over a box.
        let f = |x: f64, y: f64| ((x.sin() * y) + (3.0 * x).tanh()).clamp(-0.5, 0.7);
        let (lo, hi) = ([0.1, -0.4], [0.5, 0.3]);
        let b = Tv::box_coordinates(&lo, &hi);
        let t = b[0]
            .sin()
            .mul(b[1])
            .add(b[0].scale(3.0).tanh())
            .clamp(-0.5, 0.7);
        let c = [0.3, -0.05];
        let cb = Tv::box_coordinates(&c, &c);
        let tc = cb[0]
            .sin()
            .mul(cb[1])
            .add(cb[0].scale(3.0).tanh())
            .clamp(-0.5, 0.7);
        let xs = [Iv::new(lo[0], hi[0]), Iv::new(lo[1], hi[1])];
        let mv = t.mean_value(tc.v, &xs, &c);
        for i in 0..=50 {
            for j in 0..=50 {
                let x = lo[0] + (hi[0] - lo[0]) * i as f64 / 50.0;
                let y = lo[1] + (hi[1] - lo[1]) * j as f64 / 50.0;
                let v = f(x, y);
                assert!(t.v.contains(v) && mv.contains(v), "{v} at ({x}, {y})");
                // Slopes against the centre.
                let fc = f(c[0], c[1]);
                let s = t.g[0]
                    .mul(Iv::point(x - c[0]))
                    .add(t.g[1].mul(Iv::point(y - c[1])));
                assert!(s.widen(1e-12).contains(v - fc));
            }
        }
    }
}
