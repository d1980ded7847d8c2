//! Diagonal Gaussian policy head with a state-independent log-std.

use crate::{Mat, Vector};
use rand::Rng;
use rand_distr::StandardNormal;

/// ½ ln(2π).
pub(crate) const HALF_LN_2PI: f32 = 0.918_938_5;

/// `a ~ N(mean(s), diag(exp(log_std))²)`; `mean` comes from an [`crate::Mlp`].
///
/// All methods panic if `mean` / `actions` do not have `act_dim` rows and matching
/// shapes, or `w` does not have one entry per column.
#[derive(Clone, Debug, PartialEq)]
pub struct DiagGaussian {
    /// One entry per action dimension; a learned parameter.
    pub log_std: Vector,
}

impl DiagGaussian {
    pub fn new(act_dim: usize, init_log_std: f32) -> Self {
        DiagGaussian {
            log_std: Vector::from_element(act_dim, init_log_std),
        }
    }
    /// Action dimension (length of `log_std`).
    pub fn act_dim(&self) -> usize {
        self.log_std.len()
    }
    /// Samples actions (`act_dim × batch`) around `mean` (same shape).
    ///
    /// Draws one standard normal per entry, in column-major order (sample by sample).
    pub fn sample(&self, mean: &Mat, rng: &mut impl Rng) -> Mat {
        self.check(mean);
        let std = self.log_std.map(f32::exp);
        let mut out = mean.clone();
        let d = self.act_dim();
        if d == 0 {
            return out;
        }
        for col in out.as_mut_slice().chunks_exact_mut(d) {
            for (a, &s) in col.iter_mut().zip(std.iter()) {
                let e: f32 = rng.sample(StandardNormal);
                *a += s * e;
            }
        }
        out
    }
    /// Per-sample log-density of `actions` (a `batch`-vector).
    ///
    /// `Σ_d [ −½((a−μ)/σ)² − log σ − ½ ln 2π ]`.
    pub fn log_prob(&self, mean: &Mat, actions: &Mat) -> Vector {
        self.check(mean);
        assert_eq!(
            mean.shape(),
            actions.shape(),
            "mean and actions differ in shape"
        );
        let d = self.act_dim();
        let inv_std = self.log_std.map(|l| (-l).exp());
        let constant = -(self.log_std.sum() + d as f32 * HALF_LN_2PI);
        let mut out = Vector::from_element(mean.ncols(), constant);
        if d == 0 {
            return out;
        }
        let cols = mean
            .as_slice()
            .chunks_exact(d)
            .zip(actions.as_slice().chunks_exact(d));
        for (o, (mu, a)) in out.iter_mut().zip(cols) {
            let mut q = 0.0;
            for ((&mu, &a), &is) in mu.iter().zip(a).zip(inv_std.iter()) {
                let z = (a - mu) * is;
                q += z * z;
            }
            *o -= 0.5 * q;
        }
        out
    }
    /// Gradients of `Σ_j w_j · log_prob_j` w.r.t. the mean (`act_dim × batch`) and the
    /// log-std (`act_dim`), for per-sample weights `w` (a `batch`-vector).
    ///
    /// `d/dμ = w·(a−μ)/σ²` and `d/dlog σ_d = Σ_j w_j·(((a−μ)/σ)² − 1)`.
    pub fn log_prob_grads(&self, mean: &Mat, actions: &Mat, w: &Vector) -> (Mat, Vector) {
        self.check(mean);
        assert_eq!(
            mean.shape(),
            actions.shape(),
            "mean and actions differ in shape"
        );
        assert_eq!(w.len(), mean.ncols(), "one weight per sample expected");
        let d = self.act_dim();
        let inv_var = self.log_std.map(|l| (-2.0 * l).exp());
        let mut d_mean = Mat::zeros(d, mean.ncols());
        let mut d_log_std = Vector::zeros(d);
        if d == 0 {
            return (d_mean, d_log_std);
        }
        let cols = d_mean
            .as_mut_slice()
            .chunks_exact_mut(d)
            .zip(mean.as_slice().chunks_exact(d))
            .zip(actions.as_slice().chunks_exact(d))
            .zip(w.iter());
        for (((dm, mu), a), &wj) in cols {
            for k in 0..d {
                let diff = a[k] - mu[k];
                let g = diff * inv_var[k];
                dm[k] = wj * g;
                d_log_std[k] += wj * (diff * g - 1.0);
            }
        }
        (d_mean, d_log_std)
    }
    /// Entropy of the distribution (the same for every state): Σ (log_std + ½ ln(2πe)).
    /// Its gradient w.r.t. each log-std entry is 1.
    pub fn entropy(&self) -> f32 {
        self.log_std.sum() + self.act_dim() as f32 * (HALF_LN_2PI + 0.5)
    }

    fn check(&self, mean: &Mat) {
        assert_eq!(
            mean.nrows(),
            self.act_dim(),
            "mean has {} rows, the policy has {} action dimensions",
            mean.nrows(),
            self.act_dim()
        );
    }
}
