//! The run's lifecycle carried by the separate roles, as `polyc up` carries it: a
//! learner, a certifier and two actors as OS processes, each with its defaults, train
//! until solved, polish the critic on the frozen policy, certify the final checkpoint and
//! write `summary.json` — and survive a `kill -9` of the learner while it polishes
//! (`--resume` finishes the run in that phase). `--resume` of the finished run says so
//! and trains nothing.

use polyc_tests::*;
use proto::status::{RunPhase, RunStatus, RunSummary};
use std::time::{Duration, Instant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn separate_roles_solve_polish_survive_a_learner_kill_and_certify() {
    let mut c = Cluster::builder("lifecycle").learner(&[]).start().await;
    let (run, ep, run_dir) = (c.run.clone(), c.ep.clone(), c.run_dir());
    let session = c.client().await;
    let status = c.subscribe(&session, "status").await;
    c.start_certifier(&[]).await;
    // The names and seeds `polyc up --seed 0` gives its two workers.
    c.start_actor("actor-0", &["--seed", "1"]);
    c.start_actor("actor-1", &["--seed", "2"]);

    // Training, then polishing: the learner decides "solved" itself.
    let (_, polishing) = wait_json::<RunStatus>(
        &status,
        Duration::from_secs(420),
        &mut c.all(),
        "the learner to solve and start polishing",
        |_, s| s.phase == RunPhase::Polishing && s.polish_updates_left.is_some_and(|l| l <= 70),
    )
    .await
    .unwrap();
    assert!(
        polishing.solved_at_env_steps.is_some(),
        "polishing before solving (the budget is 300 000 steps): {polishing:?}"
    );
    assert!(
        polishing
            .eval_mean_return
            .is_some_and(|r| r >= polishing.solved_return),
        "{polishing:?}"
    );
    assert_eq!(polishing.batch_size, 4096, "{polishing:?}");
    assert_eq!(
        polishing.endpoints,
        std::slice::from_ref(&ep),
        "{polishing:?}"
    );

    // While the critic polishes, the workers sample with σ ≤ 0.3 (the default
    // --polish-exploration-std); the checkpoints keep the policy's own log-std.
    let w: Vec<proto::PolicyWeights> = get_messages(&session, &c.key("weights")).await.unwrap();
    let cap = 0.3f32.ln() + 1e-6;
    assert!(
        w.iter()
            .all(|w| !w.log_std.is_empty() && w.log_std.iter().all(|&l| l <= cap)),
        "weights published while polishing: log-std {:?}",
        w.iter().map(|w| w.log_std.clone()).collect::<Vec<_>>()
    );

    // kill -9 while polishing; the newest checkpoint says so.
    c.kill("learner");
    let newest = newest_checkpoint(&run_dir).expect("a checkpoint on disk");
    let resumed_from = newest;
    c.start_learner("learner-resumed", &["--resume"]).await;
    // It exits once done, so the wait below does not watch it.
    let mut learner = c.take("learner-resumed");
    let started = Instant::now();
    let (_, done) = wait_json::<RunStatus>(
        &status,
        Duration::from_secs(300),
        &mut c.all(),
        "the resumed learner to polish, certify and finish",
        |_, s| s.phase == RunPhase::Done,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", learner.report()));
    let resumed_log = learner.stderr();
    assert!(
        resumed_log.contains("phase polishing"),
        "the learner did not resume in the polishing phase:\n{resumed_log}"
    );
    let exit = learner.wait_exit(Duration::from_secs(30)).await;
    assert!(exit.is_some_and(|s| s.success()), "{}", learner.report());
    eprintln!(
        "resumed run finished in {:.0} s",
        started.elapsed().as_secs_f64()
    );

    // The summary: on the status and on disk, solved, the proof validated.
    let summary = done
        .summary
        .clone()
        .expect("the done status carries the summary");
    let on_disk: RunSummary = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json"),
    )
    .unwrap();
    assert_eq!(summary, on_disk);
    assert!(summary.solved, "{summary:#?}");
    assert!(summary.heldout_episodes == 100 && summary.heldout_mean_return.is_finite());
    assert_eq!(
        summary.heldout_solved,
        summary.heldout_mean_return >= polishing.solved_return,
        "{summary:#?}"
    );
    assert!(summary.policy_version > resumed_from, "{summary:#?}");
    // The solve happened once, before the kill, and the summary remembers it.
    assert_eq!(summary.solved_at_env_steps, polishing.solved_at_env_steps);
    assert_eq!(done.final_version, Some(summary.policy_version));
    assert_eq!(summary.soundness.as_deref(), Some("sound"), "{summary:#?}");
    assert_eq!(
        summary.verdict.as_deref(),
        Some("validated"),
        "{summary:#?}\n{}",
        c.reports()
    );
    assert!(summary.certified_volume_fraction.is_some_and(|f| f > 0.05));
    assert!(
        summary.heuristic_almost_verdict.is_some() && summary.heuristic_strict_verdict.is_some(),
        "the final checkpoint's heuristic checks are missing: {summary:#?}"
    );
    for f in ["landscape.png", "phase.png"] {
        assert!(
            run_dir.join(f).is_file(),
            "{f} missing: {:?}",
            list_dir(&run_dir)
        );
    }
    // Actors stop collecting once the run certifies: no new transitions after done.
    // (They idle until stopped; `--exit-when-done` makes them exit.)
    c.proc("actor-0").check_alive().unwrap();

    // `--resume` of the finished run says so, exits 0 and trains nothing.
    let before = list_dir(&run_dir.join("checkpoints"));
    let out = run_polyc(
        c.dir.path(),
        &[
            "learner",
            "--run",
            &run,
            "--runs-dir",
            c.runs_str(),
            "--resume",
        ],
        Duration::from_secs(60),
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("is finished"), "{stderr}");
    assert_eq!(before, list_dir(&run_dir.join("checkpoints")));
    assert_run_dir_whole(&run_dir, "a solved run with a learner kill");
}
