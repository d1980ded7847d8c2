//! Checkpoints: the learner's whole state — nets, normaliser, the optimisers' moments
//! and β — in one `proto::Checkpoint`, and back. Reading, writing and finding
//! checkpoint files is `runfiles`' (no role owns the files).

use crate::algo::{Polyc, PolycConfig};
use crate::lac::Lac;
use crate::sac::Sac;
use anyhow::{bail, Context, Result};
use nn::{Adam, AdamState, DiagGaussian, SquashedPolicy, Vector};
use proto::{Checkpoint, OffPolicyState, OptimizerState, SquashedHead};
use runfiles::{
    lac_critic_from_checkpoint, mlp_from_wire, mlp_to_wire, norm_from_wire, norm_to_wire,
    relu_mlp_from_wire,
};

fn opt_to_wire(a: &Adam) -> OptimizerState {
    OptimizerState {
        step: a.state.step,
        lr: a.lr,
        m: a.state.m.clone(),
        v: a.state.v.clone(),
    }
}

fn opt_from_wire(o: &OptimizerState, base_lr: f32) -> Adam {
    let mut a = Adam::new(o.m.len(), base_lr);
    a.lr = o.lr;
    a.state = AdamState {
        step: o.step,
        m: o.m.clone(),
        v: o.v.clone(),
    };
    a
}

/// Which weights a checkpoint holds and of which run: what the learner stamps on it.
pub struct Stamp<'a> {
    pub run: &'a str,
    pub env: &'a str,
    /// With `version`, the weights' name ([`Checkpoint::incarnation`]).
    pub incarnation: u64,
    pub version: u64,
    pub env_steps: u64,
}

/// The agent's state as a checkpoint; the counters and config are the service's.
pub fn to_checkpoint(
    p: &Polyc,
    stamp: Stamp<'_>,
    config_json: String,
    counters_json: String,
) -> Checkpoint {
    Checkpoint {
        run: stamp.run.to_string(),
        env: stamp.env.to_string(),
        incarnation: stamp.incarnation,
        version: stamp.version,
        env_steps: stamp.env_steps,
        created_unix_ms: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0),
        policy: mlp_to_wire(&p.policy),
        log_std: p.dist.log_std.as_slice().to_vec(),
        value: mlp_to_wire(&p.value),
        critic: mlp_to_wire(&p.critic),
        normalizer: norm_to_wire(&p.norm),
        policy_opt: opt_to_wire(&p.policy_opt),
        value_opt: opt_to_wire(&p.value_opt),
        critic_opt: opt_to_wire(&p.critic_opt),
        beta: p.beta,
        config_json,
        counters_json,
        squashed: None,
        off_policy: None,
    }
}

/// Restores nets, normaliser, optimisers and β into `p` (built with the same config).
pub fn restore(p: &mut Polyc, c: &Checkpoint) -> Result<()> {
    let policy = mlp_from_wire(&c.policy)?;
    if policy.sizes() != p.policy.sizes() {
        bail!(
            "checkpoint policy sizes {:?} differ from this configuration's {:?}",
            policy.sizes(),
            p.policy.sizes()
        );
    }
    let cfg: &PolycConfig = &p.cfg;
    p.value = mlp_from_wire(&c.value)?;
    p.critic = mlp_from_wire(&c.critic)?;
    p.policy = policy;
    p.dist = DiagGaussian {
        log_std: Vector::from_column_slice(&c.log_std),
    };
    let enabled = p.norm.enabled;
    p.norm = norm_from_wire(&c.normalizer);
    p.norm.enabled = enabled;
    p.policy_opt = opt_from_wire(&c.policy_opt, cfg.lr);
    p.value_opt = opt_from_wire(&c.value_opt, cfg.lr);
    p.critic_opt = opt_from_wire(&c.critic_opt, cfg.critic_lr);
    p.beta = c.beta;
    Ok(())
}

/// A SAC learner's state: its Lyapunov learner's fields (whose policy is SAC's
/// deterministic net), the squashed head, and the off-policy nets and optimisers. The
/// replay buffer is not stored.
pub fn sac_to_checkpoint(
    s: &Sac,
    stamp: Stamp<'_>,
    config_json: String,
    counters_json: String,
) -> Checkpoint {
    let mut c = to_checkpoint(&s.lyapunov, stamp, config_json, counters_json);
    c.squashed = Some(SquashedHead {
        log_std: mlp_to_wire(&s.log_std),
    });
    c.off_policy = Some(OffPolicyState {
        algo: "sac".into(),
        critics: s.q.iter().map(mlp_to_wire).collect(),
        targets: s.q_target.iter().map(mlp_to_wire).collect(),
        actor_opt: opt_to_wire(&s.actor_opt),
        critic_opts: s.q_opt.iter().map(opt_to_wire).collect(),
        log_alpha: s.log_alpha,
        alpha_opt: opt_to_wire(&s.alpha_opt),
        log_lambda: 0.0,
        lambda_opt: opt_to_wire(&Adam::new(1, 0.0)),
        gradient_steps: s.gradient_steps,
        target_actor: Vec::new(),
    });
    c
}

/// Restores a SAC learner (built with the same config) from its checkpoint.
pub fn restore_sac(s: &mut Sac, c: &Checkpoint) -> Result<()> {
    let (Some(head), Some(off)) = (&c.squashed, &c.off_policy) else {
        bail!("this checkpoint holds no SAC state (it was written by an on-policy learner)");
    };
    if off.algo != "sac" || off.critics.len() != 2 {
        bail!(
            "this checkpoint holds {} state with {} critics, not SAC's twin Q nets",
            off.algo,
            off.critics.len()
        );
    }
    restore(&mut s.lyapunov, c)?;
    let (pre_mean, scale) = SquashedPolicy::split(&s.lyapunov.policy)
        .context("the checkpoint's policy net does not end in a scale layer")?;
    let q = [
        relu_mlp_from_wire(&off.critics[0])?,
        relu_mlp_from_wire(&off.critics[1])?,
    ];
    if q[0].sizes() != s.q[0].sizes() {
        bail!(
            "checkpoint Q sizes {:?} differ from this configuration's {:?}",
            q[0].sizes(),
            s.q[0].sizes()
        );
    }
    s.q_target = [
        relu_mlp_from_wire(&off.targets[0])?,
        relu_mlp_from_wire(&off.targets[1])?,
    ];
    s.q = q;
    s.pre_mean = pre_mean;
    s.scale = scale;
    s.log_std = mlp_from_wire(&head.log_std)?;
    s.actor_opt = opt_from_wire(&off.actor_opt, s.cfg.lr);
    s.q_opt = [
        opt_from_wire(&off.critic_opts[0], s.cfg.lr),
        opt_from_wire(&off.critic_opts[1], s.cfg.lr),
    ];
    s.log_alpha = off.log_alpha;
    s.alpha_opt = opt_from_wire(&off.alpha_opt, s.cfg.lr);
    s.gradient_steps = off.gradient_steps;
    Ok(())
}

/// A LAC learner's state, as [`sac_to_checkpoint`] with the Lyapunov critic L and its
/// target as the one critic, λ, and the target actor. The replay buffer is not stored.
pub fn lac_to_checkpoint(
    s: &Lac,
    stamp: Stamp<'_>,
    config_json: String,
    counters_json: String,
) -> Checkpoint {
    let mut c = to_checkpoint(&s.lyapunov, stamp, config_json, counters_json);
    c.squashed = Some(SquashedHead {
        log_std: mlp_to_wire(&s.log_std),
    });
    c.off_policy = Some(OffPolicyState {
        algo: "lac".into(),
        critics: vec![mlp_to_wire(&s.l)],
        targets: vec![mlp_to_wire(&s.l_target)],
        actor_opt: opt_to_wire(&s.actor_opt),
        critic_opts: vec![opt_to_wire(&s.l_opt)],
        log_alpha: s.log_alpha,
        alpha_opt: opt_to_wire(&s.alpha_opt),
        log_lambda: s.log_lambda,
        lambda_opt: opt_to_wire(&s.lambda_opt),
        gradient_steps: s.gradient_steps,
        target_actor: vec![
            mlp_to_wire(&s.pre_mean_target),
            mlp_to_wire(&s.log_std_target),
        ],
    });
    c
}

/// Restores a LAC learner (built with the same config) from its checkpoint.
pub fn restore_lac(s: &mut Lac, c: &Checkpoint) -> Result<()> {
    let l = lac_critic_from_checkpoint(c)?;
    let (Some(head), Some(off)) = (&c.squashed, &c.off_policy) else {
        bail!("this checkpoint holds no squashed policy head");
    };
    if l.sizes() != s.l.sizes() {
        bail!(
            "checkpoint Lyapunov critic sizes {:?} differ from this configuration's {:?}",
            l.sizes(),
            s.l.sizes()
        );
    }
    restore(&mut s.lyapunov, c)?;
    let (pre_mean, scale) = SquashedPolicy::split(&s.lyapunov.policy)
        .context("the checkpoint's policy net does not end in a scale layer")?;
    s.l = l;
    s.l_target = relu_mlp_from_wire(&off.targets[0])?;
    s.pre_mean = pre_mean;
    s.scale = scale;
    s.log_std = mlp_from_wire(&head.log_std)?;
    s.pre_mean_target = mlp_from_wire(&off.target_actor[0])?;
    s.log_std_target = mlp_from_wire(&off.target_actor[1])?;
    s.actor_opt = opt_from_wire(&off.actor_opt, s.cfg.lr_actor);
    s.l_opt = opt_from_wire(&off.critic_opts[0], s.cfg.lr_lyapunov);
    s.log_alpha = off.log_alpha;
    s.alpha_opt = opt_from_wire(&off.alpha_opt, s.cfg.lr_actor);
    s.log_lambda = off.log_lambda;
    s.lambda_opt = opt_from_wire(&off.lambda_opt, s.cfg.lr_lambda);
    s.gradient_steps = off.gradient_steps;
    Ok(())
}
