//! Between `nn`'s nets and their wire form in `proto`.

use anyhow::{bail, Context, Result};
use nn::{Activation, Critic, DiagGaussian, Mlp, Policy, RunningNorm, SquashedPolicy, Vector};
use proto::{Checkpoint, MlpWeights, Normalizer, PolicyWeights, SquashedHead};

/// An MLP in wire form.
pub fn mlp_to_wire(m: &Mlp) -> MlpWeights {
    MlpWeights {
        sizes: m.sizes().iter().map(|&s| s as u32).collect(),
        params: m.to_flat(),
    }
}

/// An MLP from wire form (already validated by the decoder, re-checked here).
pub fn mlp_from_wire(w: &MlpWeights) -> Result<Mlp> {
    let sizes: Vec<usize> = w.sizes.iter().map(|&s| s as usize).collect();
    Mlp::from_flat(&sizes, &w.params).context("rebuilding an MLP from its wire form")
}

/// A normaliser in wire form; a disabled one goes out as `count == 0` with unit
/// variance, so a reader that ignores `count` still normalises by nothing.
pub fn norm_to_wire(n: &RunningNorm) -> Normalizer {
    Normalizer {
        mean: n.mean.iter().map(|&x| x as f32).collect(),
        var: if n.enabled {
            n.var.iter().map(|&x| x as f32).collect()
        } else {
            vec![1.0; n.dim()]
        },
        count: if n.enabled { n.count } else { 0.0 },
        clip: n.clip,
    }
}

/// `count == 0` on the wire means "normalisation disabled".
pub fn norm_from_wire(w: &Normalizer) -> RunningNorm {
    RunningNorm {
        mean: w.mean.iter().map(|&x| x as f64).collect(),
        var: w.var.iter().map(|&x| x as f64).collect(),
        count: w.count,
        clip: w.clip,
        enabled: w.count > 0.0,
    }
}

/// The acting policy of a weights message (what actors receive).
pub fn policy_from_weights(w: &PolicyWeights) -> Result<Policy> {
    policy_of(
        w.version,
        &w.normalizer,
        &w.policy,
        &w.log_std,
        w.squashed.as_ref(),
    )
}

/// The acting policy stored in a checkpoint.
pub fn policy_from_checkpoint(c: &Checkpoint) -> Result<Policy> {
    policy_of(
        c.version,
        &c.normalizer,
        &c.policy,
        &c.log_std,
        c.squashed.as_ref(),
    )
}

/// Weights and checkpoints carry the policy in the same five fields.
fn policy_of(
    version: u64,
    normalizer: &Normalizer,
    policy: &MlpWeights,
    log_std: &[f32],
    squashed: Option<&SquashedHead>,
) -> Result<Policy> {
    let mean = mlp_from_wire(policy).context("policy net")?;
    let squashed = match squashed {
        None => None,
        Some(h) => {
            let (pre_mean, scale) = SquashedPolicy::split(&mean)
                .context("a squashed policy's net must end in a diagonal scale layer")?;
            Some(SquashedPolicy {
                pre_mean,
                log_std: mlp_from_wire(&h.log_std).context("log-std net")?,
                scale,
            })
        }
    };
    Ok(Policy {
        version,
        norm: norm_from_wire(normalizer),
        mean,
        dist: DiagGaussian {
            log_std: Vector::from_column_slice(log_std),
        },
        squashed,
    })
}

/// The Lyapunov critic stored in a checkpoint, with the normaliser its inputs share
/// with the policy.
pub fn critic_from_checkpoint(c: &Checkpoint) -> Result<Critic> {
    Ok(Critic {
        norm: norm_from_wire(&c.normalizer),
        net: mlp_from_wire(&c.critic).context("critic net")?,
    })
}

/// An MLP with ReLU hidden layers from wire form (the wire does not carry activations:
/// the off-policy state's `algo` says which nets are ReLU).
pub fn relu_mlp_from_wire(w: &MlpWeights) -> Result<Mlp> {
    let m = mlp_from_wire(w)?;
    Mlp::from_flat_with(&m.sizes(), &m.to_flat(), Activation::Relu)
        .context("rebuilding a ReLU MLP from its wire form")
}

/// LAC's Lyapunov critic net L (ReLU; L(s, a) = Σₖ relu(zₖ)² of its output z on
/// `[obs; a/scale]`) from a checkpoint written by a LAC learner.
pub fn lac_critic_from_checkpoint(c: &Checkpoint) -> Result<Mlp> {
    let Some(off) = &c.off_policy else {
        bail!("this checkpoint holds no LAC state (it was written by an on-policy learner)");
    };
    if off.algo != "lac" || off.critics.len() != 1 || off.target_actor.len() != 2 {
        bail!(
            "this checkpoint holds {} state with {} critics, not LAC's Lyapunov critic",
            off.algo,
            off.critics.len()
        );
    }
    relu_mlp_from_wire(&off.critics[0]).context("LAC's Lyapunov critic")
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn nets_and_normalisers_survive_the_wire() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let m = Mlp::new(&[3, 8, 1], 1.0, &mut rng);
        let back = mlp_from_wire(&mlp_to_wire(&m)).unwrap();
        assert_eq!(back.sizes(), m.sizes());
        assert_eq!(back.to_flat(), m.to_flat());
        let mut short = mlp_to_wire(&m);
        short.params.pop();
        assert!(mlp_from_wire(&short).is_err());

        let mut n = RunningNorm::new(3, 5.0, true);
        n.count = 4.0;
        n.mean = vec![0.5, -1.0, 2.0];
        n.var = vec![1.5, 0.25, 4.0];
        let back = norm_from_wire(&norm_to_wire(&n));
        assert!(back.enabled);
        assert_eq!(
            (&back.mean, &back.var, back.count),
            (&n.mean, &n.var, n.count)
        );
        // Disabled goes out as count 0 and unit variance, and comes back disabled.
        n.enabled = false;
        let w = norm_to_wire(&n);
        assert_eq!((w.count, w.var.clone()), (0.0, vec![1.0; 3]));
        assert!(!norm_from_wire(&w).enabled);
    }
}
