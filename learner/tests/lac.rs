//! LAC: its hand-written gradients against finite differences; fed by two actors that
//! hold different policy versions, it still learns Pendulum; its checkpoint restores
//! the whole learner.

use actor::Rollout;
use envs::VecEnv;
use polyc_learner::lac::{LacBatch, LacGrads};
use polyc_learner::{Lac, LacConfig, PolycConfig, Segment};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn pendulum() -> (std::sync::Arc<dyn envs::Env>, envs::EnvSpec, Vec<f32>) {
    let env = envs::make("pendulum").unwrap();
    let spec = env.spec().clone();
    let mut eq = vec![0.0f32; spec.obs_dim];
    env.observe(&spec.equilibrium, &mut eq);
    (env, spec, eq)
}

/// A LAC learner whose nets have moved off their initialisation (so targets differ from
/// the online nets and λ, α are not at their initial values), and a batch to test on.
fn trained_lac_and_batch() -> (Lac, LacBatch) {
    let (env, spec, eq) = pendulum();
    let cfg = LacConfig {
        batch: 48,
        learning_starts: 64,
        actor_hidden: vec![16, 16],
        lyapunov_layers: vec![16, 16, 8],
        lr_actor: 3e-3,
        lr_lyapunov: 3e-3,
        lr_lambda: 3e-2,
        tau: 0.2,
        ..LacConfig::default()
    };
    let mut lac = Lac::new(cfg, PolycConfig::default(), &spec, eq, 4).unwrap();
    let mut rollout = Rollout::new(VecEnv::new(env, 2, 8), false);
    let mut rng = StdRng::seed_from_u64(8);
    for v in 0..4 {
        let b = rollout.collect(&lac.policy(v), 64, &mut rng);
        lac.update(&[Segment::of(&b)]).unwrap();
    }
    assert!(lac.gradient_steps > 0);
    let replay = std::sync::Arc::clone(&lac.replay);
    let batch = lac.draw(&replay.lock().unwrap());
    (lac, batch)
}

/// Central differences of `loss` along 24 coordinates of `params(lac)`, against
/// the analytic gradient `grad`. f32 nets: step 1e-3 (the losses are quartic in L's
/// weights, so 1e-2 already shows the truncation error on the largest entries),
/// agreement to 3 % of the gradient's largest entry. ReLU kinks crossed by a step
/// would show as a mismatch; the seeds keep them away.
fn check(
    name: &str,
    lac: &Lac,
    batch: &LacBatch,
    params: fn(&mut Lac) -> Vec<&mut [f32]>,
    grad: &[f32],
    loss: fn(&Lac, &LacBatch) -> f64,
) {
    let largest = grad.iter().fold(0.0f32, |m, g| m.max(g.abs()));
    assert!(largest > 0.0, "{name}: gradient is all zero");
    let mut rng = StdRng::seed_from_u64(11);
    let n = grad.len();
    let h = 1e-3f32;
    let mut worst = 0.0f32;
    // The 8 largest entries (where a wrong factor shows against the tolerance) and 16
    // drawn at random.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| grad[b].abs().total_cmp(&grad[a].abs()));
    let picked: Vec<usize> = order[..8.min(n)]
        .iter()
        .copied()
        .chain((0..16).map(|_| rng.gen_range(0..n)))
        .collect();
    for i in picked {
        let at = |delta: f32| {
            let mut l = lac.clone();
            let mut flat = params(&mut l);
            let mut idx = i;
            for s in flat.iter_mut() {
                if idx < s.len() {
                    s[idx] += delta;
                    break;
                }
                idx -= s.len();
            }
            loss(&l, batch)
        };
        let fd = ((at(h) - at(-h)) / (2.0 * h as f64)) as f32;
        worst = worst.max((fd - grad[i]).abs());
        assert!(
            (fd - grad[i]).abs() <= 0.03 * largest,
            "{name}[{i}]: analytic {} vs finite difference {fd} (largest {largest})",
            grad[i]
        );
    }
    assert!(worst.is_finite());
}

fn flat(g: &nn::MlpGrads) -> Vec<f32> {
    g.to_flat()
}

fn grads(lac: &Lac, batch: &LacBatch) -> LacGrads {
    lac.losses_and_grads(batch).1
}

#[test]
fn lyapunov_critic_gradient_matches_finite_differences() {
    let (lac, batch) = trained_lac_and_batch();
    let g = grads(&lac, &batch);
    check(
        "L",
        &lac,
        &batch,
        |l| l.l.param_slices_mut(),
        &flat(&g.l),
        |l, b| l.losses_and_grads(b).0.lyapunov,
    );
}

#[test]
fn actor_gradient_matches_finite_differences() {
    let (lac, batch) = trained_lac_and_batch();
    let g = grads(&lac, &batch);
    check(
        "μ",
        &lac,
        &batch,
        |l| l.pre_mean.param_slices_mut(),
        &flat(&g.pre_mean),
        |l, b| l.losses_and_grads(b).0.actor,
    );
    check(
        "log σ",
        &lac,
        &batch,
        |l| l.log_std.param_slices_mut(),
        &flat(&g.log_std),
        |l, b| l.losses_and_grads(b).0.actor,
    );
}

/// λ's loss is −log λ·ΔL and α's is −log α·(mean log π + H̄): their gradients are the
/// negated constraint and entropy gap of the same batch.
#[test]
fn multiplier_and_temperature_gradients_are_the_constraint_and_the_entropy_gap() {
    let (lac, batch) = trained_lac_and_batch();
    let (losses, g) = lac.losses_and_grads(&batch);
    assert_eq!(g.log_lambda, -(losses.delta_l as f32));
    let target = -1.0f32; // −|A| for Pendulum
    assert!((g.log_alpha - (losses.entropy as f32 - target)).abs() < 1e-5);
    assert!(lac.lambda() > 0.0 && lac.lambda() <= 1.0);
}

#[test]
fn lac_fed_by_actors_at_different_policy_versions_trains_and_improves() {
    let (env, spec, eq) = pendulum();
    let mut lac = Lac::new(LacConfig::default(), PolycConfig::default(), &spec, eq, 0).unwrap();
    let eval = |lac: &Lac| {
        actor::evaluate(&env, &lac.policy(0), 20, 99, None)
            .unwrap()
            .mean_return
    };
    let before = eval(&lac);
    let mut fresh = Rollout::new(VecEnv::new(env.clone(), 2, 1), false);
    let mut stale = Rollout::new(VecEnv::new(env.clone(), 2, 2), false);
    let mut rng = StdRng::seed_from_u64(3);
    let mut stale_policy = lac.policy(0);
    let mut lagged = 0usize;
    let mut best = f64::NEG_INFINITY;
    for version in 0..60u64 {
        if version % 5 == 0 {
            stale_policy = lac.policy(version);
        }
        let a = fresh.collect(&lac.policy(version), 64, &mut rng);
        let b = stale.collect(&stale_policy, 64, &mut rng);
        if b.policy_version < version {
            lagged += b.len();
        }
        let stats = lac.update(&[Segment::of(&a), Segment::of(&b)]).unwrap();
        assert_eq!(stats.transitions, 256);
        let m = &stats.metrics;
        assert!(m.value_loss.is_finite() && m.policy_loss.is_finite());
        assert!(m
            .lagrange_multiplier
            .is_some_and(|l| (0.0..=1.0).contains(&l)));
        if version % 10 == 9 {
            best = best.max(eval(&lac));
        }
    }
    assert!(
        lagged >= 40 * 128,
        "the stale actor's batches were lagged: {lagged}"
    );
    // 15 360 env steps, 11 488 gradient steps with the authors' defaults (learning
    // starts after 1000 transitions, 0.8 steps per transition).
    assert!(
        best >= -300.0 && best > before + 500.0,
        "best evaluation {best:.1} (untrained {before:.1})"
    );
}

/// A LAC learner's checkpoint holds what resuming needs: every net and target, α, λ,
/// the optimisers and the step count come back, and the deterministic action is the
/// same.
#[test]
fn a_lac_checkpoint_restores_the_whole_learner() {
    use polyc_learner::checkpoint::{lac_to_checkpoint, restore_lac, Stamp};
    let (lac, _) = trained_lac_and_batch();
    let (_, spec, eq) = pendulum();
    let stamp = Stamp {
        run: "r",
        env: "pendulum",
        incarnation: 9,
        version: 4,
        env_steps: 512,
    };
    let c = lac_to_checkpoint(&lac, stamp, "{}".into(), "{}".into());
    let c: proto::Checkpoint = proto::decode(&proto::encode(&c)).unwrap();
    let mut back = Lac::new(lac.cfg.clone(), PolycConfig::default(), &spec, eq, 2).unwrap();
    restore_lac(&mut back, &c).unwrap();
    assert_eq!(back.pre_mean, lac.pre_mean);
    assert_eq!(back.log_std, lac.log_std);
    assert_eq!(back.pre_mean_target, lac.pre_mean_target);
    assert_eq!(back.log_std_target, lac.log_std_target);
    assert_eq!(back.l, lac.l);
    assert_eq!(back.l_target, lac.l_target);
    assert_eq!(
        (back.log_alpha, back.log_lambda, back.gradient_steps),
        (lac.log_alpha, lac.log_lambda, lac.gradient_steps)
    );
    assert_eq!(back.l_opt.state, lac.l_opt.state);
    assert_eq!(back.lambda_opt.state, lac.lambda_opt.state);
    let obs = nn::Mat::from_fn(3, 8, |i, j| ((i * 8 + j) as f32 * 0.3).sin());
    assert_eq!(back.policy(4).act_mean(&obs), lac.policy(4).act_mean(&obs));
    // A SAC learner refuses it.
    let mut sac = polyc_learner::Sac::new(
        polyc_learner::SacConfig::default(),
        PolycConfig::default(),
        &spec,
        lac.lyapunov.equilibrium_obs.clone(),
        0,
    )
    .unwrap();
    let err = polyc_learner::checkpoint::restore_sac(&mut sac, &c).unwrap_err();
    assert!(err.to_string().contains("lac"), "{err}");
}
