//! SAC is off-policy: fed by two actors that hold different policy versions (one
//! always current, one refreshed every fifth update), it still learns Pendulum.

use actor::Rollout;
use envs::VecEnv;
use polyc_learner::{PolycConfig, Sac, SacConfig, Segment};
use rand::rngs::StdRng;
use rand::SeedableRng;

#[test]
fn sac_fed_by_actors_at_different_policy_versions_trains_and_improves() {
    let env = envs::make("pendulum").unwrap();
    let spec = env.spec().clone();
    let mut eq = vec![0.0f32; spec.obs_dim];
    env.observe(&spec.equilibrium, &mut eq);
    let mut sac = Sac::new(SacConfig::default(), PolycConfig::default(), &spec, eq, 0).unwrap();
    let eval = |sac: &Sac| {
        actor::evaluate(&env, &sac.policy(0), 20, 99, None)
            .unwrap()
            .mean_return
    };
    let before = eval(&sac);

    let mut fresh = Rollout::new(VecEnv::new(env.clone(), 2, 1), false);
    let mut stale = Rollout::new(VecEnv::new(env.clone(), 2, 2), false);
    let mut rng = StdRng::seed_from_u64(3);
    let mut stale_policy = sac.policy(0);
    let mut lagged = 0usize;
    let mut best = f64::NEG_INFINITY;
    for version in 0..60u64 {
        if version % 5 == 0 {
            stale_policy = sac.policy(version);
        }
        let a = fresh.collect(&sac.policy(version), 64, &mut rng);
        let b = stale.collect(&stale_policy, 64, &mut rng);
        assert_eq!(a.policy_version, version);
        if b.policy_version < version {
            lagged += b.len();
        }
        let stats = sac.update(&[Segment::of(&a), Segment::of(&b)]).unwrap();
        assert_eq!(stats.transitions, 256);
        assert!(stats.metrics.value_loss.is_finite() && stats.metrics.policy_loss.is_finite());
        if version % 10 == 9 {
            best = best.max(eval(&sac));
        }
    }
    assert!(
        lagged >= 40 * 128,
        "the stale actor's batches were lagged: {lagged}"
    );
    // 15 360 env steps, 15 360 gradient steps: SB3's SAC solves Pendulum (≥ −200) in
    // about this many; from about −1200 untrained.
    assert!(
        best >= -300.0 && best > before + 500.0,
        "best evaluation {best:.1} (untrained {before:.1})"
    );
}

/// A SAC learner's checkpoint holds what resuming needs: restored into a fresh learner,
/// every net, α and the step count come back, and the deterministic action is the same.
#[test]
fn a_sac_checkpoint_restores_the_whole_learner() {
    use polyc_learner::checkpoint::{restore_sac, sac_to_checkpoint, Stamp};
    let env = envs::make("pendulum").unwrap();
    let spec = env.spec().clone();
    let mut eq = vec![0.0f32; spec.obs_dim];
    env.observe(&spec.equilibrium, &mut eq);
    let cfg = SacConfig {
        learning_starts: 64,
        ..SacConfig::default()
    };
    let mut sac = Sac::new(cfg.clone(), PolycConfig::default(), &spec, eq.clone(), 1).unwrap();
    let mut rollout = Rollout::new(VecEnv::new(env.clone(), 2, 5), false);
    let mut rng = StdRng::seed_from_u64(5);
    for v in 0..3 {
        let b = rollout.collect(&sac.policy(v), 64, &mut rng);
        sac.update(&[Segment::of(&b)]).unwrap();
    }
    let stamp = Stamp {
        run: "r",
        env: "pendulum",
        incarnation: 9,
        version: 3,
        env_steps: 384,
    };
    let c = sac_to_checkpoint(&sac, stamp, "{}".into(), "{}".into());
    // Through the wire format and its validation.
    let c: proto::Checkpoint = proto::decode(&proto::encode(&c)).unwrap();
    let mut back = Sac::new(cfg, PolycConfig::default(), &spec, eq, 2).unwrap();
    restore_sac(&mut back, &c).unwrap();
    assert_eq!(back.pre_mean, sac.pre_mean);
    assert_eq!(back.log_std, sac.log_std);
    assert_eq!(back.q, sac.q);
    assert_eq!(back.q_target, sac.q_target);
    assert_eq!(
        (back.log_alpha, back.gradient_steps),
        (sac.log_alpha, sac.gradient_steps)
    );
    assert_eq!(back.actor_opt.state, sac.actor_opt.state);
    let obs = nn::Mat::from_fn(3, 8, |i, j| ((i * 8 + j) as f32 * 0.3).sin());
    assert_eq!(back.policy(3).act_mean(&obs), sac.policy(3).act_mean(&obs));
    // The deterministic net is scale ⊙ tanh(μ): inside the action box.
    assert!(sac.policy(3).act_mean(&obs).iter().all(|a| a.abs() < 2.0));
}
