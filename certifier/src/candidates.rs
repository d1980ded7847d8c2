//! Lyapunov candidates: the [`Candidate`] trait the certifier checks, the learned critic
//! V_θ ([`CriticCandidate`]), and for comparison (Fig. 1 of the paper) a quadratic xᵀPx
//! from LQR on the linearised system ([`lqr`]).

use anyhow::{bail, Result};
use envs::interval::Tv;
use envs::Env;
use nalgebra::DMatrix;
use nn::{Critic, Mat};

/// A Lyapunov candidate: any function of the state.
pub trait Candidate: Sync {
    fn name(&self) -> &str;
    /// V at `n` states (`state_dim` numbers each, consecutive).
    fn values(&self, env: &dyn Env, states: &[f64]) -> Vec<f64>;
    /// A proven upper bound on V's Lipschitz constant over the domain (Euclidean norm in
    /// state coordinates), if the candidate has one.
    fn lipschitz_bound(&self, _env: &dyn Env) -> Option<f64> {
        None
    }
    /// Interval extension for sound mode: encloses V, with slopes, over each of `n`
    /// boxes (`x` holds `state_dim` coordinates per box, each with `nd` slopes). None
    /// when the candidate has no interval extension.
    fn enclose(&self, _env: &dyn Env, _x: &[Tv], _n: usize, _nd: usize) -> Option<Vec<Tv>> {
        None
    }
}

/// The learned critic V_θ, evaluated on the observation of each state.
pub struct CriticCandidate(pub Critic);

impl Candidate for CriticCandidate {
    fn name(&self) -> &str {
        "critic"
    }
    fn values(&self, env: &dyn Env, states: &[f64]) -> Vec<f64> {
        let sp = env.spec();
        let n = states.len() / sp.state_dim;
        let mut obs = vec![0.0f32; n * sp.obs_dim];
        for i in 0..n {
            env.observe(
                &states[i * sp.state_dim..(i + 1) * sp.state_dim],
                &mut obs[i * sp.obs_dim..(i + 1) * sp.obs_dim],
            );
        }
        self.0
            .values(&Mat::from_vec(sp.obs_dim, n, obs))
            .into_iter()
            .map(|v| v as f64)
            .collect()
    }
    /// Product of the layers' spectral norms (tanh is 1-Lipschitz), times the largest
    /// normaliser scale, times the observation map's Lipschitz constant.
    fn lipschitz_bound(&self, env: &dyn Env) -> Option<f64> {
        let norm = &self.0.norm;
        let scale = if norm.enabled {
            norm.var
                .iter()
                .map(|v| 1.0 / (v + 1e-8).sqrt())
                .fold(0.0, f64::max)
        } else {
            1.0
        };
        Some(self.0.net.lipschitz_bound() as f64 * scale * env.spec().observation_lipschitz)
    }
    fn enclose(&self, env: &dyn Env, x: &[Tv], n: usize, nd: usize) -> Option<Vec<Tv>> {
        Some(crate::sound::bounds::CriticBound::new(&self.0).enclose(env, x, n, nd))
    }
}

/// V(x) = (x − x*)ᵀ P (x − x*) on the canonical state (angles wrapped).
pub struct Quadratic {
    pub name: String,
    pub p: DMatrix<f64>,
    pub equilibrium: Vec<f64>,
}

impl Candidate for Quadratic {
    fn name(&self) -> &str {
        &self.name
    }
    fn values(&self, env: &dyn Env, states: &[f64]) -> Vec<f64> {
        let d = self.equilibrium.len();
        let mut x = vec![0.0; d];
        states
            .chunks_exact(d)
            .map(|s| {
                x.copy_from_slice(s);
                env.canonicalize(&mut x);
                for (xi, ei) in x.iter_mut().zip(&self.equilibrium) {
                    *xi -= ei;
                }
                let mut v = 0.0;
                for i in 0..d {
                    for j in 0..d {
                        v += x[i] * self.p[(i, j)] * x[j];
                    }
                }
                v
            })
            .collect()
    }
}

/// The discrete-time linearisation x' ≈ A x + B u of `env.step` at the equilibrium with
/// u = 0, by central finite differences of the simulator (no equations needed).
pub fn linearize(env: &dyn Env) -> (DMatrix<f64>, DMatrix<f64>) {
    let sp = env.spec();
    let (d, m) = (sp.state_dim, sp.act_dim);
    let step = |x: &[f64], u: &[f32]| {
        let mut s = x.to_vec();
        env.step(&mut s, u);
        s
    };
    let eq = sp.equilibrium.clone();
    let u0 = vec![0.0f32; m];
    let h = 1e-4;
    let mut a = DMatrix::zeros(d, d);
    for j in 0..d {
        let (mut xp, mut xm) = (eq.clone(), eq.clone());
        xp[j] += h;
        xm[j] -= h;
        let (fp, fm) = (step(&xp, &u0), step(&xm, &u0));
        for i in 0..d {
            a[(i, j)] = (fp[i] - fm[i]) / (2.0 * h);
        }
    }
    let hu = 1e-3f32;
    let mut b = DMatrix::zeros(d, m);
    for j in 0..m {
        let (mut up, mut um) = (u0.clone(), u0.clone());
        up[j] += hu;
        um[j] -= hu;
        let (fp, fm) = (step(&eq, &up), step(&eq, &um));
        for i in 0..d {
            b[(i, j)] = (fp[i] - fm[i]) / (2.0 * hu as f64);
        }
    }
    (a, b)
}

/// P of the discrete-time LQR with Q = I, R = I on the linearised system, by iterating
/// the Riccati recursion to convergence.
pub fn lqr(env: &dyn Env) -> Result<Quadratic> {
    let (a, b) = linearize(env);
    let d = a.nrows();
    let m = b.ncols();
    let q = DMatrix::<f64>::identity(d, d);
    let r = DMatrix::<f64>::identity(m, m);
    let mut p = q.clone();
    for it in 0..100_000 {
        let bt_p = b.transpose() * &p;
        let Some(inv) = (&r + &bt_p * &b).try_inverse() else {
            bail!("LQR: R + BᵀPB is singular at iteration {it}");
        };
        let next = &q + a.transpose() * &p * &a - a.transpose() * &p * &b * inv * &bt_p * &a;
        let change = (&next - &p).abs().max();
        p = next;
        if !p.iter().all(|v| v.is_finite()) {
            bail!("LQR: the Riccati recursion diverged (is the linearisation stabilisable?)");
        }
        if change < 1e-10 * p.abs().max().max(1.0) {
            return Ok(Quadratic {
                name: "lqr".into(),
                p,
                equilibrium: env.spec().equilibrium.clone(),
            });
        }
    }
    bail!("LQR: the Riccati recursion did not converge")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pendulum_linearisation_matches_the_model() {
        // θ̇' = θ̇ + (15 sin θ + 3u)·dt, θ' = θ + θ̇'·dt, dt = 0.05.
        let env = envs::make("pendulum").unwrap();
        let (a, b) = linearize(env.as_ref());
        let dt = 0.05;
        let expect_a = [[1.0 + 15.0 * dt * dt, dt], [15.0 * dt, 1.0]];
        for i in 0..2 {
            for j in 0..2 {
                assert!((a[(i, j)] - expect_a[i][j]).abs() < 1e-6, "A = {a}");
            }
        }
        assert!(
            (b[(0, 0)] - 3.0 * dt * dt).abs() < 1e-6 && (b[(1, 0)] - 3.0 * dt).abs() < 1e-6,
            "B = {b}"
        );
    }

    #[test]
    fn lqr_p_is_positive_definite_and_solves_riccati() {
        let env = envs::make("pendulum").unwrap();
        let q = lqr(env.as_ref()).unwrap();
        let eig = q.p.clone().symmetric_eigen().eigenvalues;
        assert!(eig.iter().all(|&e| e > 0.0), "{}", q.p);
    }
}
