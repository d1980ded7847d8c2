//! Facts about the certification domain D that every method uses: its description in
//! the certificate, which faces the certified set must keep off, and the equilibrium's
//! neighbourhood N.

use crate::config::CertifyConfig;
use envs::EnvSpec;
use proto::status::Interval;

/// The certificate's description of D: one interval per state coordinate, with the
/// periodic and invariant flags the check used.
pub fn domain_intervals(sp: &EnvSpec, cfg: &CertifyConfig) -> Vec<Interval> {
    sp.domain
        .iter()
        .zip(&sp.state_names)
        .enumerate()
        .map(|(k, (r, name))| Interval {
            name: name.to_string(),
            low: r.0,
            high: r.1,
            periodic: sp.periodic[k],
            invariant: cfg.use_invariant_faces && sp.invariant[k],
        })
        .collect()
}

/// Whether canonicalised `x` lies in the equilibrium's neighbourhood N: every coordinate
/// within `roa_tolerance_fraction` of its domain width (canonicalises `x` in place).
pub fn in_target(sp: &EnvSpec, cfg: &CertifyConfig, x: &mut [f64]) -> bool {
    wrap_periodic(sp, x);
    (0..x.len()).all(|k| {
        (x[k] - sp.equilibrium[k]).abs()
            <= cfg.roa_tolerance_fraction * (sp.domain[k].1 - sp.domain[k].0)
    })
}

/// Maps periodic coordinates into their domain interval.
pub fn wrap_periodic(sp: &EnvSpec, x: &mut [f64]) {
    for (k, xk) in x.iter_mut().enumerate() {
        if sp.periodic[k] {
            let (lo, hi) = sp.domain[k];
            *xk = lo + (*xk - lo).rem_euclid(hi - lo);
        }
    }
}

/// Whether axis `k` has faces the certified set must keep off: not periodic, and not
/// marked invariant (when `cfg.use_invariant_faces` lets invariant faces be touched).
pub fn has_faces(sp: &EnvSpec, cfg: &CertifyConfig, k: usize) -> bool {
    !(sp.periodic[k] || cfg.use_invariant_faces && sp.invariant[k])
}
