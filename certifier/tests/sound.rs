//! Known answers of sound mode: hand-made systems and candidates whose right answer is
//! worked out here, and the committed Pendulum fixture.
//!
//! Each test states what it asserts; the systems are small, so the paving is kept
//! coarse (`sound_initial`, `sound_max_depth`) and the Monte-Carlo parts short.

use envs::interval::{Iv, Tv};
use envs::{Env, EnvSpec};
use nalgebra::DMatrix;
use nn::{DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::candidates::Quadratic;
use polyc_certifier::{certify, Candidate, CertifyConfig, CriticCandidate, Mode};
use proto::status::Certificate;
use rand::RngCore;
use std::sync::Arc;

const U: f64 = f64::EPSILON / 2.0;

/// x' = A·x + B·u on a box of R² (no periodic axis, no invariant face), observation x.
struct Affine {
    a: [[f64; 2]; 2],
    /// `2 × act_dim`.
    b: Vec<[f64; 2]>,
    spec: EnvSpec,
}

impl Affine {
    fn env(a: [[f64; 2]; 2], b: Vec<[f64; 2]>, dt: f64, domain: [(f64, f64); 2]) -> Arc<dyn Env> {
        let m = b.len();
        Arc::new(Self {
            a,
            b,
            spec: EnvSpec {
                id: "affine",
                obs_dim: 2,
                act_dim: m,
                state_dim: 2,
                action_low: vec![-10.0; m],
                action_high: vec![10.0; m],
                dt,
                max_episode_steps: 1000,
                state_names: vec!["x", "y"],
                action_names: vec!["u"; m],
                domain: domain.to_vec(),
                periodic: vec![false, false],
                invariant: vec![false, false],
                observation_lipschitz: 1.0,
                equilibrium: vec![0.0, 0.0],
                solved_return: 0.0,
            },
        })
    }
}

impl Env for Affine {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&self, _rng: &mut dyn RngCore, state: &mut [f64]) {
        state.fill(0.1);
    }
    fn observe(&self, s: &[f64], obs: &mut [f32]) {
        obs[0] = s[0] as f32;
        obs[1] = s[1] as f32;
    }
    fn step(&self, s: &mut [f64], u: &[f32]) -> f64 {
        let x = [s[0], s[1]];
        for (i, si) in s.iter_mut().enumerate() {
            let mut v = self.a[i][0] * x[0] + self.a[i][1] * x[1];
            for (k, bk) in self.b.iter().enumerate() {
                v += bk[i] * u[k] as f64;
            }
            *si = v;
        }
        0.0
    }
    fn observe_enclosure(&self, s: &[Tv], obs: &mut [Tv]) -> bool {
        obs[0] = s[0];
        obs[1] = s[1];
        true
    }
    fn step_enclosure(&self, s: &mut [Tv], u: &[Tv]) -> bool {
        let x = [s[0], s[1]];
        for (i, si) in s.iter_mut().enumerate() {
            let mut v = x[0].scale(self.a[i][0]).add(x[1].scale(self.a[i][1]));
            for (k, bk) in self.b.iter().enumerate() {
                v = v.add(u[k].scale(bk[i]));
            }
            *si = v;
        }
        true
    }
    /// At most 2 + act_dim products and as many sums per coordinate: each rounding is
    /// below U times the sum of the magnitudes involved (γₙ of Higham, generously).
    fn step_rounding(&self) -> f64 {
        let xm = self
            .spec
            .domain
            .iter()
            .map(|r| r.0.abs().max(r.1.abs()))
            .fold(0.0, f64::max);
        let um = 10.0;
        let size = (0..2)
            .map(|i| {
                (self.a[i][0].abs() + self.a[i][1].abs()) * xm
                    + self.b.iter().map(|b| b[i].abs() * um).sum::<f64>()
            })
            .fold(0.0, f64::max);
        2.0 * (4 + 2 * self.b.len()) as f64 * U * size + 1e-300
    }
}

/// A policy whose mean is the linear map `k` (rows: actions) of the observation.
fn linear_policy(k: &[[f32; 2]]) -> Policy {
    let m = k.len();
    let mut mean = Mlp::from_flat(&[2, m], &vec![0.0; 2 * m + m]).unwrap();
    for (i, row) in k.iter().enumerate() {
        mean.weights[0][(i, 0)] = row[0];
        mean.weights[0][(i, 1)] = row[1];
    }
    Policy {
        squashed: None,
        version: 0,
        norm: RunningNorm::new(2, 10.0, false),
        mean,
        dist: DiagGaussian::new(m, 0.0),
    }
}

/// Solves the discrete Lyapunov equation AᵀPA − P = −I.
fn discrete_lyapunov(a: &DMatrix<f64>) -> DMatrix<f64> {
    let d = a.nrows();
    let at = a.transpose();
    let lhs = DMatrix::identity(d * d, d * d) - at.kronecker(&at);
    let rhs = DMatrix::from_fn(d * d, 1, |i, _| if i % (d + 1) == 0 { 1.0 } else { 0.0 });
    let p = lhs.lu().solve(&rhs).unwrap();
    DMatrix::from_fn(d, d, |i, k| 0.5 * (p[(i + k * d, 0)] + p[(k + i * d, 0)]))
}

/// A small, fast configuration: `initial` boxes per axis, `depth` halvings. The known
/// answers below are about the sublevel set S, so the backward-reachability extension
/// is off unless a test turns it on.
fn sound_config(initial: usize, depth: u32) -> CertifyConfig {
    CertifyConfig {
        mode: Mode::Sound,
        sound_extension_cells: 0,
        sound_initial: initial,
        sound_max_depth: depth,
        grid: vec![101, 101],
        mc_trials: 200,
        mc_horizon: 300,
        roa_samples: 200,
        roa_horizon: 300,
        ..CertifyConfig::default()
    }
}

fn summary(c: &Certificate) -> String {
    let mut c = c.clone();
    c.claim.clear();
    c.assumptions.clear();
    c.counterexamples.truncate(3);
    format!("{c:#?}")
}

/// Known answer 1: x' = A x + B u with u = K x: the closed loop A + BK = λ·R(45°) with
/// λ = 0.625·√2, V = xᵀPx with AᵀPA − P = −I, i.e. P = I/(1 − λ²), on D = [−1, 1]² whose faces
/// the dynamics may cross.
///
/// The analytic largest invariant level: S_c = {V ≤ c} ∩ D is the disc of radius
/// r = √(c(1 − λ²)) cut by the square. V(F(x)) = λ²V(x), so F(S_c) lies in the disc of
/// radius λr, and S_c is invariant iff F(S_c) ⊂ D. For r ≤ 1/λ that holds (λr ≤ 1). For
/// 1/λ < r ≤ √2 the point of S_c on the diagonal at radius r, (r/√2, r/√2), maps to
/// (0, λr), outside D. So the largest invariant level is r* = 1/λ, i.e.
/// c* = 1/(λ²(1 − λ²)) = 1/(0.78125 · 0.21875) ≈ 5.8514 — above the level 1/(1 − λ²)
/// of the largest disc inside D, so the faces bound the certificate through F(S) ⊂ D,
/// not through S ⊂ D.
#[test]
fn linear_lqr_like_system_certifies_the_analytic_invariant_level() {
    let s = 0.625;
    let a = [[1.0, 0.125], [0.0, 1.0]];
    // B = I and K = λR(45°) − A, all dyadic (exact in f32 and f64).
    let k = [
        [s as f32 - 1.0, -(s as f32) - 0.125],
        [s as f32, s as f32 - 1.0],
    ];
    let env = Affine::env(
        a,
        vec![[1.0, 0.0], [0.0, 1.0]],
        0.1,
        [(-1.0, 1.0), (-1.0, 1.0)],
    );
    let acl = DMatrix::from_row_slice(2, 2, &[s, -s, s, s]);
    let p = discrete_lyapunov(&acl);
    let lam2: f64 = 2.0 * s * s;
    assert!((p[(0, 0)] - 1.0 / (1.0 - lam2)).abs() < 1e-9 && p[(0, 1)].abs() < 1e-9);
    let analytic = 1.0 / (lam2 * (1.0 - lam2));
    let cand = Quadratic {
        name: "lyapunov".into(),
        p,
        equilibrium: vec![0.0, 0.0],
    };
    let cfg = sound_config(16, 6);
    let (cert, _) = certify(&env, &linear_policy(&k), &cand, &cfg, "t", 0).unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    assert_eq!(cert.soundness, "sound");
    let c2 = cert.c2.unwrap();
    eprintln!(
        "c2 {c2}, analytic {analytic}; {}",
        cert.sound.as_ref().unwrap().limited_by
    );
    assert!(
        c2 <= analytic && c2 >= 0.95 * analytic,
        "c2 {c2} vs the analytic invariant level {analytic}: {}",
        summary(&cert)
    );
    // What stops it is F(S) ⊂ D, not the decrease condition.
    let report = cert.sound.as_ref().unwrap();
    assert!(
        report.limited_by.contains("leave D"),
        "{}",
        report.limited_by
    );
    // The certified set reaches past the largest disc inside D.
    assert!(c2 > 1.2 / (1.0 - lam2), "{c2}");
    // The proven volume: S_{c2} is inside S_{c*}, whose area is that of the disc of
    // radius 1/λ cut by the square.
    let r = (c2 * (1.0 - lam2)).sqrt();
    let n = 2000;
    let inside = (0..n * n)
        .filter(|i| {
            let x = -1.0 + 2.0 * ((i / n) as f64 + 0.5) / n as f64;
            let y = -1.0 + 2.0 * ((i % n) as f64 + 0.5) / n as f64;
            x * x + y * y <= r * r
        })
        .count() as f64
        / (n * n) as f64;
    assert!(
        cert.certified_volume_fraction <= inside + 1e-3
            && cert.certified_volume_fraction >= 0.9 * inside,
        "volume {} vs {inside}",
        cert.certified_volume_fraction
    );
    assert!(cert.mc_success_fraction == 1.0, "{}", summary(&cert));
}

/// A cancelled proof (the certifier's way to stop an intermediate checkpoint's proof
/// when the final one arrives) returns an error, never a certificate: the system of
/// known answer 1, which validates uncancelled, with the flag raised before it starts.
#[test]
fn a_cancelled_proof_returns_no_certificate() {
    let s = 0.625;
    let k = [
        [s as f32 - 1.0, -(s as f32) - 0.125],
        [s as f32, s as f32 - 1.0],
    ];
    let env = Affine::env(
        [[1.0, 0.125], [0.0, 1.0]],
        vec![[1.0, 0.0], [0.0, 1.0]],
        0.1,
        [(-1.0, 1.0), (-1.0, 1.0)],
    );
    let cand = Quadratic {
        name: "lyapunov".into(),
        p: discrete_lyapunov(&DMatrix::from_row_slice(2, 2, &[s, -s, s, s])),
        equilibrium: vec![0.0, 0.0],
    };
    let cancel = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let cfg = CertifyConfig {
        cancel: Some(cancel.clone()),
        ..sound_config(16, 6)
    };
    let (cert, _) = certify(&env, &linear_policy(&k), &cand, &cfg, "t", 0).unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    cancel.store(true, std::sync::atomic::Ordering::Relaxed);
    let Err(err) = certify(&env, &linear_policy(&k), &cand, &cfg, "t", 0) else {
        panic!("a cancelled proof gave a certificate");
    };
    assert!(format!("{err:#}").contains("cancelled"), "{err:#}");
}

/// V = |x|² plus a piecewise-linear tent of height `h` and L1 half-width `w` at `b`
/// (built from |·| and a clip, so its interval extension is exact up to rounding).
struct Tent {
    b: [f64; 2],
    w: f64,
    h: f64,
}

impl Tent {
    fn value(&self, x: f64, y: f64) -> f64 {
        let t = 1.0 - ((x - self.b[0]).abs() + (y - self.b[1]).abs()) / self.w;
        x * x + y * y + self.h * t.clamp(0.0, 1.0)
    }
}

impl Candidate for Tent {
    fn name(&self) -> &str {
        "tent"
    }
    fn values(&self, _env: &dyn Env, states: &[f64]) -> Vec<f64> {
        states
            .chunks_exact(2)
            .map(|s| self.value(s[0], s[1]))
            .collect()
    }
    fn enclose(&self, _env: &dyn Env, x: &[Tv], _n: usize, nd: usize) -> Option<Vec<Tv>> {
        Some(
            x.chunks_exact(2)
                .map(|s| {
                    let l1 = s[0]
                        .add_scalar(-self.b[0])
                        .abs()
                        .add(s[1].add_scalar(-self.b[1]).abs());
                    let t = Tv::constant(Iv::point(1.0), nd)
                        .sub(l1.scale(1.0 / self.w))
                        .clamp(0.0, 1.0);
                    s[0].sqr().add(s[1].sqr()).add(t.scale(self.h))
                })
                .collect(),
        )
    }
}

/// Known answer 2: A planted bump narrower than a grid cell. x' = 0.998·x, V = |x|² + a
/// tent of L1 half-width 0.0015 and height 0.02 centred on a corner of the 301×301 grid's
/// cells (so no cell centre is within 0.0066 of it). Where the flow climbs the tent's outer
/// flank V rises: the decrease condition fails on a region about 0.004 across at V ≈ 0.25,
/// deep inside {V ≤ 2} = D which would otherwise be certified. Almost mode on the default
/// grid sees no violating centre and validates a set containing the bump; sound mode must
/// stop below it.
#[test]
fn a_bump_narrower_than_a_grid_cell_is_found_by_sound_mode_and_missed_by_the_grid() {
    let lam = 0.998;
    let env = Affine::env(
        [[lam, 0.0], [0.0, lam]],
        vec![[0.0, 0.0]],
        0.01,
        [(-1.0, 1.0), (-1.0, 1.0)],
    );
    let policy = linear_policy(&[[0.0, 0.0]]);
    let h = 2.0 / 301.0;
    let cand = Tent {
        b: [-1.0 + 226.0 * h, -1.0 + 150.0 * h],
        w: 0.0015,
        h: 0.02,
    };
    // The violating states, densely sampled: G = V(F(x)) − (1 − aΔt)V(x) ≥ 0.
    let k = 1.0 - 0.1 * 0.01;
    let mut violating = Vec::new();
    let step = 2e-5;
    for i in -300..=300 {
        for j in -300..=300 {
            let (x, y) = (cand.b[0] + i as f64 * step, cand.b[1] + j as f64 * step);
            if cand.value(lam * x, lam * y) - k * cand.value(x, y) >= 0.0 {
                violating.push((x, y, cand.value(x, y)));
            }
        }
    }
    assert!(
        violating.len() > 100,
        "{} violating samples",
        violating.len()
    );
    let v_min = violating.iter().map(|v| v.2).fold(f64::INFINITY, f64::min);
    let v_max = violating.iter().map(|v| v.2).fold(0.0, f64::max);
    // No cell centre of the heuristic grid is among them.
    let centre = |t: f64| ((t + 1.0) / h - 0.5).round() * h + 0.5 * h - 1.0;
    for &(x, y, _) in &violating {
        assert!((x - centre(x)).abs() > 1e-3 || (y - centre(y)).abs() > 1e-3);
    }

    let almost_cfg = CertifyConfig {
        mode: Mode::Almost,
        grid: vec![301, 301],
        mc_trials: 300,
        mc_horizon: 3000,
        roa_samples: 300,
        roa_horizon: 3000,
        ..CertifyConfig::default()
    };
    let (almost, land) = certify(&env, &policy, &cand, &almost_cfg, "t", 0).unwrap();
    assert_eq!(almost.verdict, "validated", "{}", summary(&almost));
    // The only violating centre of the grid is the equilibrium's (where G = 0).
    for (i, _) in land.violating.iter().enumerate().filter(|(_, &v)| v) {
        let (x, y) = (
            -1.0 + ((i / 301) as f64 + 0.5) * h,
            -1.0 + ((i % 301) as f64 + 0.5) * h,
        );
        assert!(
            x.abs() < 1e-9 && y.abs() < 1e-9,
            "violating centre ({x}, {y})"
        );
    }
    assert!(
        almost.c2.unwrap() > v_max,
        "the heuristic set should hold the bump: c2 {:?} vs {v_max}",
        almost.c2
    );

    let cfg = CertifyConfig {
        mc_horizon: 3000,
        ..sound_config(16, 7)
    };
    let (sound, _) = certify(&env, &policy, &cand, &cfg, "t", 0).unwrap();
    assert_eq!(sound.verdict, "validated", "{}", summary(&sound));
    let c2 = sound.c2.unwrap();
    eprintln!(
        "almost c2 {:?}, sound c2 {c2}, violations at V ∈ [{v_min}, {v_max}]; {}",
        almost.c2,
        sound.sound.as_ref().unwrap().limited_by
    );
    assert!(
        c2 < v_min,
        "sound c2 {c2} reaches the violations at V ≥ {v_min}: {}",
        summary(&sound)
    );
    // It certifies everything below the bump, not next to nothing.
    assert!(c2 > 0.9 * v_min, "c2 {c2}: {}", summary(&sound));
}

/// θ' = θ − 0.005·sin θ (θ periodic), y' = 0.98·y, observation (sin θ, y): the
/// cylinder S¹ × [−1, 1], the stable fixed point (0, 0) and the unstable one (π, 0).
struct Cylinder {
    spec: EnvSpec,
}

impl Cylinder {
    const ALPHA: f64 = 0.005;
    const MU: f64 = 0.98;
    fn env() -> Arc<dyn Env> {
        use std::f64::consts::PI;
        Arc::new(Self {
            spec: EnvSpec {
                id: "cylinder",
                obs_dim: 2,
                act_dim: 1,
                state_dim: 2,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                dt: 0.01,
                max_episode_steps: 1000,
                state_names: vec!["theta", "y"],
                action_names: vec!["u"],
                domain: vec![(-PI, PI), (-1.0, 1.0)],
                periodic: vec![true, false],
                invariant: vec![false, false],
                observation_lipschitz: 1.0,
                equilibrium: vec![0.0, 0.0],
                solved_return: 0.0,
            },
        })
    }
}

impl Env for Cylinder {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&self, _rng: &mut dyn RngCore, state: &mut [f64]) {
        state.fill(0.1);
    }
    fn observe(&self, s: &[f64], obs: &mut [f32]) {
        obs[0] = s[0].sin() as f32;
        obs[1] = s[1] as f32;
    }
    fn step(&self, s: &mut [f64], _u: &[f32]) -> f64 {
        s[0] -= Self::ALPHA * s[0].sin();
        s[1] *= Self::MU;
        0.0
    }
    fn canonicalize(&self, s: &mut [f64]) {
        use std::f64::consts::PI;
        s[0] = (s[0] + PI).rem_euclid(2.0 * PI) - PI;
    }
    fn observe_enclosure(&self, s: &[Tv], obs: &mut [Tv]) -> bool {
        obs[0] = s[0].sin();
        obs[1] = s[1];
        true
    }
    fn step_enclosure(&self, s: &mut [Tv], _u: &[Tv]) -> bool {
        s[0] = s[0].sub(s[0].sin().scale(Self::ALPHA));
        s[1] = s[1].scale(Self::MU);
        true
    }
    /// Two roundings of numbers below 7 and libm's sin: far below 1e-14.
    fn step_rounding(&self) -> f64 {
        1e-14
    }
}

/// The wrapped quadratic θ² + y² (the library's [`Quadratic`], which wraps θ) plus a
/// ring: a tent in y alone, of half-width `w` and height `h` at y = `y0`.
struct Ring {
    q: Quadratic,
    y0: f64,
    w: f64,
    h: f64,
}

impl Ring {
    fn bump(&self, y: f64) -> f64 {
        self.h * (1.0 - (y - self.y0).abs() / self.w).clamp(0.0, 1.0)
    }
}

impl Candidate for Ring {
    fn name(&self) -> &str {
        "ring"
    }
    fn values(&self, env: &dyn Env, states: &[f64]) -> Vec<f64> {
        let mut v = self.q.values(env, states);
        for (vi, s) in v.iter_mut().zip(states.chunks_exact(2)) {
            *vi += self.bump(s[1]);
        }
        v
    }
    fn enclose(&self, env: &dyn Env, x: &[Tv], n: usize, nd: usize) -> Option<Vec<Tv>> {
        let mut v = self.q.enclose(env, x, n, nd)?;
        for (vi, s) in v.iter_mut().zip(x.chunks_exact(2)) {
            let t = Tv::constant(Iv::point(1.0), nd)
                .sub(s[1].add_scalar(-self.y0).abs().scale(1.0 / self.w))
                .clamp(0.0, 1.0);
            *vi = vi.add(t.scale(self.h));
        }
        Some(v)
    }
}

/// Known answer 3: A ring of violations around the cylinder. V = θ² + y² plus a low ridge
/// (a tent of height 0.04, half-width 0.002) along the whole circle at y = y0 ≈ 0.498; y' =
/// 0.98·y carries every state with y ≈ y0/0.98 onto the ridge in one step, which V's rate
/// condition does not allow: it fails on a band y ∈ ≈ [0.506, 0.510] all the way around θ
/// (θ contracts too slowly to make up for it), between two rows of the heuristic grids'
/// cell centres. Every path from the equilibrium to the band crosses the ridge, at best at
/// θ = 0 where V peaks at y0² + 0.04 ≈ 0.288 (V's y-part rises on the ridge's inner flank,
/// as its slope 20 beats 2y): that is the level at which the band joins the equilibrium's
/// component, and the sound c2 must stay below it.
#[test]
fn a_ring_of_violations_around_a_cylinder_is_never_inside_the_certified_set() {
    let env = Cylinder::env();
    let h = 2.0 / 301.0;
    // The band's middle y0/μ on a boundary between cell rows 226 and 227.
    let y0 = Cylinder::MU * (-1.0 + 227.0 * h);
    let cand = Ring {
        q: Quadratic {
            name: "q".into(),
            p: DMatrix::identity(2, 2),
            equilibrium: vec![0.0, 0.0],
        },
        y0,
        w: 0.002,
        h: 0.04,
    };
    let k = 1.0 - 0.1 * 0.01;
    let ridge_level = y0 * y0 + cand.h;
    // The band, sampled on a fine grid of y for 64 angles around the circle.
    let mut band_min = f64::INFINITY;
    let mut angles_hit = 0;
    for i in 0..64 {
        let th = -std::f64::consts::PI + (i as f64 + 0.5) * std::f64::consts::TAU / 64.0;
        let mut hit = false;
        for j in 0..4000 {
            let y = 0.49 + j as f64 * 1e-5;
            let x = [th, y];
            let mut fx = x;
            env.step(&mut fx, &[0.0]);
            let v = cand.values(env.as_ref(), &x)[0];
            if cand.values(env.as_ref(), &fx)[0] - k * v >= 0.0 && y > y0 + cand.w {
                band_min = band_min.min(v);
                hit = true;
            }
        }
        angles_hit += hit as usize;
    }
    assert_eq!(angles_hit, 64, "the band must go all around");
    assert!(
        band_min > 0.25 && band_min < ridge_level,
        "{band_min} {ridge_level}"
    );
    let cfg = CertifyConfig {
        mc_horizon: 3000,
        ..sound_config(16, 7)
    };
    let (cert, _) = certify(&env, &linear_policy(&[[0.0, 0.0]]), &cand, &cfg, "t", 0).unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    let c2 = cert.c2.unwrap();
    eprintln!(
        "c2 {c2}, band from V = {band_min}, ridge {ridge_level}; {}",
        cert.sound.as_ref().unwrap().limited_by
    );
    assert!(
        c2 < ridge_level,
        "c2 {c2} reaches the ring (it joins at V = {ridge_level}): {}",
        summary(&cert)
    );
    // Everything below the ridge is certified, not next to nothing.
    assert!(c2 > 0.9 * y0 * y0, "c2 {c2}: {}", summary(&cert));
}

/// V = |x|² plus a tent in x alone, of half-width `w` and height `h` at x = `m`: a moat.
struct Moat {
    m: f64,
    w: f64,
    h: f64,
}

impl Moat {
    fn value(&self, x: f64, y: f64) -> f64 {
        x * x + y * y + self.h * (1.0 - (x - self.m).abs() / self.w).clamp(0.0, 1.0)
    }
}

impl Candidate for Moat {
    fn name(&self) -> &str {
        "moat"
    }
    fn values(&self, _env: &dyn Env, states: &[f64]) -> Vec<f64> {
        states
            .chunks_exact(2)
            .map(|s| self.value(s[0], s[1]))
            .collect()
    }
    fn enclose(&self, _env: &dyn Env, x: &[Tv], _n: usize, nd: usize) -> Option<Vec<Tv>> {
        Some(
            x.chunks_exact(2)
                .map(|s| {
                    let t = Tv::constant(Iv::point(1.0), nd)
                        .sub(s[0].add_scalar(-self.m).abs().scale(1.0 / self.w))
                        .clamp(0.0, 1.0);
                    s[0].sqr().add(s[1].sqr()).add(t.scale(self.h))
                })
                .collect(),
        )
    }
}

/// Known answer 5: A one-step jump across a thin moat. x' = −0.9·x, y' = 0.5·y, V = |x|² +
/// a moat (tent of height 1, half-width 0.002) at x = −0.3. For 0.09 < c < 1.09, {V ≤ c}
/// has two components: the equilibrium's (x > −0.298) and another (x < −0.302), where the
/// decrease condition holds (V(F(x)) = 0.81x² + 0.25y²). States with x > 0.3356 jump in one
/// step over the moat into the other component; they join the equilibrium's component at V
/// = 0.3356² ≈ 0.1126. (By continuity the states just before them, with −0.9x on the moat,
/// violate the decrease condition: a thin strip at x ∈ ≈ [0.331, 0.336].) The certificate
/// must not certify a level at which the jump lands in the other component: it must stop
/// below the jump's level, and say why.
#[test]
fn a_jump_across_a_thin_moat_into_another_component_is_not_certified() {
    let env = Affine::env(
        [[-0.9, 0.0], [0.0, 0.5]],
        vec![[0.0, 0.0]],
        0.01,
        [(-1.0, 1.0), (-1.0, 1.0)],
    );
    let cand = Moat {
        m: -0.3,
        w: 0.002,
        h: 1.0,
    };
    let jump_level = ((0.3 + cand.w) / 0.9f64).powi(2);
    let other_level = (0.3 + cand.w).powi(2);
    let (cert, _) = certify(
        &env,
        &linear_policy(&[[0.0, 0.0]]),
        &cand,
        &sound_config(16, 7),
        "t",
        0,
    )
    .unwrap();
    let report = cert.sound.as_ref().unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    let c2 = cert.c2.unwrap();
    eprintln!(
        "c2 {c2}, jump from V = {jump_level}, other component from {other_level}; {}",
        report.limited_by
    );
    assert!(
        c2 < jump_level,
        "c2 {c2} lets states jump into the other component (from V = {jump_level}): {}",
        summary(&cert)
    );
    assert!(
        report.limited_by.contains("another component")
            || report.limited_by.contains("violated")
            || report.limited_by.contains("could not be decided"),
        "{}",
        report.limited_by
    );
    // The certified set is the equilibrium's component alone.
    assert_eq!(report.components, Some(1), "{}", summary(&cert));
    assert!(c2 > other_level, "c2 {c2}: {}", summary(&cert));
}

/// Known answer 5b: the moat's system with the backward-reachability extension on. S
/// stops below the jump level as above, but F contracts all of D (|x| by 0.9 with a
/// change of sign, |y| by 0.5 per step), so every state reaches S: S ∪ R must be D, up
/// to rounding at its faces. From the corner (1, 1) the closed loop needs 10 steps to
/// come within |x| ≤ 0.35 (0.9¹⁰ ≈ 0.349) — the least it needs to be in S, whose radius is
/// about √c2 < 0.34 — so the proven bound on the steps to S must be at least 10.
#[test]
fn the_extension_proves_every_state_of_a_contracting_system_reaches_s() {
    let env = Affine::env(
        [[-0.9, 0.0], [0.0, 0.5]],
        vec![[0.0, 0.0]],
        0.01,
        [(-1.0, 1.0), (-1.0, 1.0)],
    );
    let cand = Moat {
        m: -0.3,
        w: 0.002,
        h: 1.0,
    };
    let cfg = CertifyConfig {
        sound_extension_cells: 1 << 16,
        ..sound_config(16, 7)
    };
    let (cert, landscape) =
        certify(&env, &linear_policy(&[[0.0, 0.0]]), &cand, &cfg, "t", 0).unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    let report = cert.sound.as_ref().unwrap();
    assert!(report.sublevel_volume_fraction < 0.1, "{}", summary(&cert));
    assert!(
        cert.certified_volume_fraction > 0.999,
        "S ∪ R is {} of D: {}",
        cert.certified_volume_fraction,
        summary(&cert)
    );
    assert_eq!(report.extension_per_axis, 256);
    assert!(
        report.extension_max_steps >= 10,
        "a bound of {} steps is below the 10 the corner needs",
        report.extension_max_steps
    );
    assert_eq!(report.components, Some(1), "{}", summary(&cert));
    assert!(landscape.certified.iter().all(|&c| c));
    assert_eq!(cert.mc_success_fraction, 1.0, "{}", summary(&cert));
}

/// Known answer 5c: a candidate whose minimum is not at the fixed point. F(x) = x/2 on
/// D = [−1, 1]², V(x) = |x − m|² with m = (½, 0). At m no motion lowers V, and
/// V(F(x)) − V(x) = x·(m − ¾x) ≥ 0 on the whole disc with diameter from 0 to 4m/3, so no
/// box of that disc outside E (here the disc of radius 0.2) can be proven by V, at any
/// budget. E's own quadratic falls by ¾ of itself every step, so the basin T grows to
/// the largest ellipsoid of E's shape in D (radius 0.99), which holds that disc; outside
/// T V falls everywhere and F(D) ⊂ D, so all of D is certified, through T.
#[test]
fn a_critic_whose_minimum_is_off_the_fixed_point_is_certified_through_the_basin() {
    let env = Affine::env(
        [[0.5, 0.0], [0.0, 0.5]],
        vec![[0.0, 0.0]],
        0.01,
        [(-1.0, 1.0), (-1.0, 1.0)],
    );
    let cand = Quadratic {
        name: "offset".into(),
        p: DMatrix::identity(2, 2),
        equilibrium: vec![0.5, 0.0],
    };
    let cfg = sound_config(16, 6);
    let (cert, _) = certify(&env, &linear_policy(&[[0.0, 0.0]]), &cand, &cfg, "t", 0).unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    let report = cert.sound.as_ref().unwrap();
    // E is the disc of radius 0.2 (a tenth of D), T that of radius 0.99 (R = √1.8·I).
    let r = 1.8f64.sqrt();
    assert!(
        (report.local_radius / r - 0.2).abs() < 1e-9,
        "E's radius {}",
        report.local_radius / r
    );
    assert!(
        (report.basin_radius / r - 0.99).abs() < 1e-6,
        "T's radius {}: {}",
        report.basin_radius / r,
        summary(&cert)
    );
    assert!(report.basin_boxes > 0 && report.basin_max_steps >= 1);
    assert!(
        cert.claim.contains("outside the ellipsoid T = ") && cert.claim.contains("outside E"),
        "{}",
        cert.claim
    );
    assert!(
        cert.certified_volume_fraction > 0.999,
        "{} of D: {}",
        cert.certified_volume_fraction,
        summary(&cert)
    );
    assert_eq!(cert.mc_success_fraction, 1.0, "{}", summary(&cert));
}

/// x' = −x³ + 1.5x² + 0.5x (the Euler step of −x(x − ½)(x − 1) with h·k = 1), y' = y/2:
/// fixed points at x = 0 (stable, the equilibrium), ½ (unstable) and 1 (stable again),
/// each with y = 0. D = [−½, 3/2] × [−1, 1], shifted by half a cell of the 256² grid so
/// that (1, 0) is a cell's centre; F maps D into D.
struct Bistable {
    spec: EnvSpec,
}

impl Bistable {
    const W: f64 = 2.0 / 256.0;
    fn env() -> Arc<dyn Env> {
        let h = Self::W / 2.0;
        Arc::new(Self {
            spec: EnvSpec {
                id: "bistable",
                obs_dim: 2,
                act_dim: 1,
                state_dim: 2,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                dt: 0.01,
                max_episode_steps: 1000,
                state_names: vec!["x", "y"],
                action_names: vec!["u"],
                domain: vec![(-0.5 - h, 1.5 - h), (-1.0 - h, 1.0 - h)],
                periodic: vec![false, false],
                invariant: vec![false, false],
                observation_lipschitz: 1.0,
                equilibrium: vec![0.0, 0.0],
                solved_return: 0.0,
            },
        })
    }
}

impl Env for Bistable {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&self, _rng: &mut dyn RngCore, state: &mut [f64]) {
        state.fill(0.1);
    }
    fn observe(&self, s: &[f64], obs: &mut [f32]) {
        obs[0] = s[0] as f32;
        obs[1] = s[1] as f32;
    }
    fn step(&self, s: &mut [f64], _u: &[f32]) -> f64 {
        let x = s[0];
        s[0] = -(x * x * x) + 1.5 * (x * x) + 0.5 * x;
        s[1] *= 0.5;
        0.0
    }
    fn observe_enclosure(&self, s: &[Tv], obs: &mut [Tv]) -> bool {
        obs[0] = s[0];
        obs[1] = s[1];
        true
    }
    fn step_enclosure(&self, s: &mut [Tv], _u: &[Tv]) -> bool {
        let x = s[0];
        let x2 = x.sqr();
        s[0] = x2.mul(x).scale(-1.0).add(x2.scale(1.5)).add(x.scale(0.5));
        s[1] = s[1].scale(0.5);
        true
    }
    /// Five roundings of terms below 3.4 in magnitude, generously.
    fn step_rounding(&self) -> f64 {
        16.0 * U * 8.0
    }
}

/// Known answer 5c: a second stable fixed point outside S. With V = x² + y², S is a disc
/// inside x < ½ (V's decrease fails as x nears the unstable point). Beyond it, every
/// state with x < ½ reaches S, but those with x > ½ go to the stable point (1, 0),
/// whose cell F maps strictly into itself. That cell must never be accepted (its only
/// successor is itself), nor any cell of its basin: S ∪ R stays within x < ½ (half of
/// D), the fixed point is listed as stable and outside the set.
#[test]
fn a_second_attractor_and_its_basin_are_never_in_the_extension() {
    let env = Bistable::env();
    let cand = Quadratic {
        name: "q".into(),
        p: DMatrix::identity(2, 2),
        equilibrium: vec![0.0, 0.0],
    };
    let cfg = CertifyConfig {
        sound_extension_cells: 1 << 16,
        ..sound_config(16, 7)
    };
    let (cert, landscape) =
        certify(&env, &linear_policy(&[[0.0, 0.0]]), &cand, &cfg, "t", 0).unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    let report = cert.sound.as_ref().unwrap();
    assert_eq!(report.extension_per_axis, 256);
    let other = cert
        .fixed_points
        .iter()
        .find(|f| (f.state[0] - 1.0).abs() < 1e-6 && f.state[1].abs() < 1e-6)
        .unwrap_or_else(|| panic!("no fixed point at (1, 0): {:#?}", cert.fixed_points));
    assert_eq!(other.kind, "stable", "{other:?}");
    assert!(!other.in_certified_set, "{other:?}");
    // Half of D lies at x < ½; R fills most of it beyond S, and none of the rest.
    assert!(
        cert.certified_volume_fraction > 0.4 && cert.certified_volume_fraction <= 0.5,
        "S ∪ R is {} of D: {}",
        cert.certified_volume_fraction,
        summary(&cert)
    );
    assert!(report.sublevel_volume_fraction < 0.3, "{}", summary(&cert));
    for (i, _) in landscape.certified.iter().enumerate().filter(|(_, &c)| c) {
        let (lo, hi) = landscape.domain[0];
        let x = lo + (i / landscape.grid[1]) as f64 * (hi - lo) / landscape.grid[0] as f64;
        assert!(x < 0.5, "a display cell from x = {x} is certified");
    }
}

/// Known answer 6: outward rounding at the certificate level: x' = λx, y' = 0.5y,
/// V = x² + y², a = 0.1, with λ·λ rounding to exactly 1 − aΔt, so that in
/// round-to-nearest V(F(x)) and (1 − aΔt)·V(x) evaluate equal at dyadic states on the
/// x-axis.
/// - Δt = 0.1 and λ the f64 nearest √0.99: λ² exceeds 0.99 by a quarter of an ulp, so in
///   the reals the rate condition fails on the whole x-axis: nothing beyond the
///   local-stability ellipsoid may be certified.
/// - Δt = 0.07 and λ the f64 just below √0.993: λ² falls short of 0.993 by a third of an
///   ulp, so the condition holds everywhere but at 0 and no state may be published as a
///   proven counterexample.
/// - With λ² 0.05 below 0.99 the same system certifies nearly all of D.
#[test]
fn rate_conditions_decided_by_a_fraction_of_an_ulp_are_neither_certified_nor_refuted() {
    let policy = linear_policy(&[[0.0, 0.0]]);
    let cand = Quadratic {
        name: "q".into(),
        p: DMatrix::identity(2, 2),
        equilibrium: vec![0.0, 0.0],
    };
    let cfg = sound_config(16, 6);
    let make = |l: f64, dt: f64| {
        Affine::env(
            [[l, 0.0], [0.0, 0.5]],
            vec![[0.0, 0.0]],
            dt,
            [(-1.0, 1.0), (-1.0, 1.0)],
        )
    };

    let k: f64 = 1.0 - 0.1 * 0.1;
    let lam = 0.99498743710662f64;
    assert_eq!(lam * lam, k, "round-to-nearest sees equality");
    assert!(lam.mul_add(lam, -k) > 0.0, "the exact λ² exceeds 1 − aΔt");
    let (cert, _) = certify(&make(lam, 0.1), &policy, &cand, &cfg, "t", 0).unwrap();
    eprintln!("λ² above: c2 {:?}; {:?}", cert.c2, cert.reasons);
    let e_x = cert.sound.as_ref().unwrap().local_box_high[0];
    // Any level the search settles on lies below V on the x-axis just outside E.
    assert!(
        cert.c2.is_none_or(|c2| c2 <= 1.01 * e_x * e_x),
        "{}",
        summary(&cert)
    );
    assert_eq!(cert.verdict, "not_validated", "{}", summary(&cert));
    assert_eq!(cert.certified_volume_fraction, 0.0);

    let k: f64 = 1.0 - 0.1 * 0.07;
    let lam = 0.9964938534682489f64;
    assert_eq!(lam * lam, k, "round-to-nearest sees equality");
    assert!(lam.mul_add(lam, -k) < 0.0, "the exact λ² is below 1 − aΔt");
    let (cert, _) = certify(&make(lam, 0.07), &policy, &cand, &cfg, "t", 0).unwrap();
    eprintln!("λ² below: c2 {:?}; {:?}", cert.c2, cert.reasons);
    // V ≥ 0 is enclosed exactly on E, so the proof's offset is 0 and its condition is V's.
    assert!(cert.sound.as_ref().unwrap().v_offset.abs() < 1e-300);
    assert!(
        cert.counterexamples.is_empty(),
        "counterexamples where the condition holds: {:?}",
        &cert.counterexamples[..cert.counterexamples.len().min(5)]
    );

    let (control, _) = certify(&make((0.94f64).sqrt(), 0.1), &policy, &cand, &cfg, "t", 0).unwrap();
    assert_eq!(control.verdict, "validated", "{}", summary(&control));
    assert!(
        control.certified_volume_fraction > 0.9,
        "{}",
        summary(&control)
    );
    // Nothing limits the level there: c2 is V's maximum over D (2, at the corners), a
    // finite number that survives JSON.
    let c2 = control.c2.unwrap();
    assert!((2.0..2.01).contains(&c2), "c2 {c2}: {}", summary(&control));
    let back: Certificate =
        serde_json::from_str(&serde_json::to_string(&control).unwrap()).unwrap();
    assert_eq!(back.c2, Some(c2));
}

/// The LQR quadratic (periodic θ wrapped) certifies the pendulum under a linear
/// controller on (sin θ, θ̇) in sound mode.
#[test]
fn lqr_candidate_certifies_the_pendulum_in_sound_mode() {
    let env = envs::make("pendulum").unwrap();
    let cand = polyc_certifier::candidates::lqr(env.as_ref()).unwrap();
    let mut mean = Mlp::from_flat(&[3, 1], &[0.0; 4]).unwrap();
    mean.weights[0][(0, 1)] = -10.0;
    mean.weights[0][(0, 2)] = -2.0;
    let policy = Policy {
        squashed: None,
        version: 0,
        norm: RunningNorm::new(3, 10.0, false),
        mean,
        dist: DiagGaussian::new(1, 0.0),
    };
    let cfg = CertifyConfig {
        grid: vec![101, 101],
        ..sound_config(32, 5)
    };
    let (cert, _) = certify(&env, &policy, &cand, &cfg, "t", 0).unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    assert!(cert.certified_volume_fraction > 0.01, "{}", summary(&cert));
}

/// Known answer 4: The committed Pendulum checkpoint: the sound certificate validates and
/// lists the closed loop's fixed points — the equilibrium near θ ≈ −0.007, the two saddles
/// at θ = ±0.4115 rad (proven, outside S, with V above c2) and an unstable one near the
/// hanging position — and Monte-Carlo from S succeeds every time.
#[test]
fn pendulum_fixture_certificate_lists_its_saddles() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/pendulum-seed0-v93.bin"
    );
    let ckpt = proto::decode::<proto::Checkpoint>(&std::fs::read(path).unwrap()).unwrap();
    let env = envs::make(&ckpt.env).unwrap();
    let policy = runfiles::policy_from_checkpoint(&ckpt).unwrap();
    let cand = CriticCandidate(runfiles::critic_from_checkpoint(&ckpt).unwrap());
    let cfg = CertifyConfig {
        roa_samples: 500,
        ..CertifyConfig::default()
    };
    assert_eq!(cfg.mode, Mode::Sound);
    let (cert, landscape) = certify(&env, &policy, &cand, &cfg, "t", ckpt.version).unwrap();
    assert_eq!(cert.verdict, "validated", "{}", summary(&cert));
    assert_eq!(cert.soundness, "sound");
    let c2 = cert.c2.unwrap();
    let fps = &cert.fixed_points;
    for sign in [-1.0, 1.0] {
        let saddle = fps
            .iter()
            .find(|f| f.kind == "saddle" && (f.state[0] - sign * 0.4115).abs() < 1e-3)
            .unwrap_or_else(|| panic!("no saddle at θ = {}: {fps:#?}", sign * 0.4115));
        assert!(saddle.state[1].abs() < 1e-9, "{saddle:?}");
        assert!(saddle.proven && !saddle.in_certified_set, "{saddle:?}");
        assert!(saddle.v_low > c2, "{saddle:?} vs c2 {c2}");
        assert!(saddle.box_low[0] <= saddle.state[0] && saddle.state[0] <= saddle.box_high[0]);
    }
    let eq = fps
        .iter()
        .find(|f| f.kind == "equilibrium")
        .expect("the equilibrium");
    assert!((eq.state[0] + 0.007).abs() < 1e-3, "{eq:?}");
    assert!(eq.proven && eq.in_certified_set, "{eq:?}");
    let hanging = fps
        .iter()
        .find(|f| f.kind == "unstable")
        .expect("an unstable fixed point");
    let from_hanging = (hanging.state[0].abs() - std::f64::consts::PI).abs();
    assert!(from_hanging < 0.1, "{hanging:?}");
    assert!(
        !hanging.in_certified_set && hanging.v_low > c2,
        "{hanging:?}"
    );
    assert!(fps
        .iter()
        .all(|f| f.kind == "equilibrium" || !f.in_certified_set));
    assert_eq!(cert.mc_success_fraction, 1.0, "{}", summary(&cert));
    assert!(cert.mc_trials > 0);

    // Beyond S, the backward-reachability extension R: most of D, none of the saddles
    // or the hanging point (checked above: no fixed point but x* is in the set).
    let report = cert.sound.as_ref().unwrap();
    // The critic's minimum lies in E: no basin T is needed, none is built.
    assert_eq!(report.basin_radius, 0.0, "{}", summary(&cert));
    assert!(
        report.sublevel_volume_fraction > 0.1 && report.sublevel_volume_fraction < 0.3,
        "{}",
        summary(&cert)
    );
    assert!(
        cert.certified_volume_fraction > 0.7,
        "S ∪ R covers {} of D: {}",
        cert.certified_volume_fraction,
        summary(&cert)
    );
    assert!(report.extension_cells > 0 && report.extension_per_axis == 1024);
    assert_eq!(
        (report.sublevel_components, report.sublevel_holes),
        (Some(1), Some(0)),
        "S alone is one disc-like component"
    );
    assert!(cert.claim.contains("Beyond S, R:"), "{}", cert.claim);
    // An independent check of the claim between the Monte-Carlo samples: from the
    // centre of every 5th display cell the landscape marks certified, the closed loop
    // (deployed arithmetic) is at the equilibrium after the promised steps and 400 more.
    let mut starts = Vec::new();
    for (i, _) in landscape
        .certified
        .iter()
        .enumerate()
        .filter(|(_, &c)| c)
        .step_by(5)
    {
        let (r, c) = (i / landscape.grid[1], i % landscape.grid[1]);
        for (k, j) in [r, c].into_iter().enumerate() {
            let (lo, hi) = landscape.domain[k];
            starts.push(lo + (j as f64 + 0.5) * (hi - lo) / landscape.grid[k] as f64);
        }
    }
    assert!(starts.len() > 2 * 10_000, "{} starts", starts.len() / 2);
    let mut x = starts.clone();
    for _ in 0..report.extension_max_steps + 400 {
        polyc_certifier::closed_loop::closed_loop_step(env.as_ref(), &policy, &mut x);
    }
    for (s, x) in starts.chunks_exact(2).zip(x.chunks_exact(2)) {
        let mut x = x.to_vec();
        env.canonicalize(&mut x);
        assert!(
            (x[0] - eq.state[0]).abs() < 1e-2 && x[1].abs() < 1e-2,
            "from {s:?} the closed loop is at {x:?}, not at the equilibrium {:?}",
            eq.state
        );
    }
}
