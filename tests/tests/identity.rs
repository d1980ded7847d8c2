//! One identity per run: a version number names one set of weights across learner
//! restarts, one learner trains a run at a time, and one live process holds a worker id.

use polyc_tests::*;
use proto::status::LearnerMetrics;
use proto::{Checkpoint, PolicyWeights};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

/// Small batches, so versions come quickly.
const LEARNER: [&str; 4] = ["--batch-size", "2048", "--checkpoint-every", "4"];

/// Weights received on `sub` until `pred` holds for the newest (or `timeout`), appended
/// to `seen`; fails early when any of `procs` exits.
async fn collect_weights(
    sub: &Subscriber<FifoChannelHandler<Sample>>,
    seen: &mut Vec<PolicyWeights>,
    timeout: Duration,
    procs: &mut [&mut Proc],
    what: &str,
    pred: impl Fn(&PolicyWeights) -> bool,
) {
    let deadline = Instant::now() + timeout;
    loop {
        for p in procs.iter_mut() {
            if let Err(e) = p.check_alive() {
                panic!("while waiting for {what}: {e:#}");
            }
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}; versions seen {:?}",
            seen.iter().map(|w| w.version).collect::<Vec<_>>()
        );
        let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(250), sub.recv_async()).await
        else {
            continue;
        };
        let w: PolicyWeights = proto::decode(&s.payload().to_bytes()).expect("weights decode");
        let done = pred(&w);
        seen.push(w);
        if done {
            return;
        }
    }
}

/// Every checkpoint file of the run, decoded.
fn checkpoints(run_dir: &Path) -> Vec<Checkpoint> {
    let dir = run_dir.join("checkpoints");
    list_dir(&dir)
        .iter()
        .filter(|n| checkpoint_version(n).is_some())
        .map(|n| runfiles::load(&dir.join(n)).expect("checkpoint decodes"))
        .collect()
}

/// Versions only rise on `weights`, and no version is published by two incarnations.
fn assert_versions_unique_and_rising(seen: &[PolicyWeights]) {
    let versions: Vec<(u64, u64)> = seen.iter().map(|w| (w.version, w.incarnation)).collect();
    assert!(
        versions.windows(2).all(|p| p[1].0 > p[0].0),
        "weights versions did not strictly rise: {versions:x?}"
    );
    let mut by_version: BTreeMap<u64, u64> = BTreeMap::new();
    for (v, inc) in &versions {
        if let Some(other) = by_version.insert(*v, *inc) {
            assert_eq!(
                other, *inc,
                "version {v} was published by two incarnations: {versions:x?}"
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resumed_learner_never_publishes_a_version_again() {
    let mut c = Cluster::builder("hw").learner(&LEARNER).start().await;
    let run_dir = c.run_dir();
    let session = c.client().await;
    let weights = c.subscribe(&session, "weights").await;
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    let mut seen = Vec::new();
    // Between checkpoints 4 and 8: what was published after 4 is on no checkpoint.
    collect_weights(
        &weights,
        &mut seen,
        Duration::from_secs(60),
        &mut c.all(),
        "version 6 of the first learner",
        |w| w.version >= 6 && w.version % 4 != 0,
    )
    .await;
    c.kill("learner");
    let before_kill = seen.last().unwrap().version;
    let newest = newest_checkpoint(&run_dir).expect("a checkpoint before the kill");
    assert!(
        newest < before_kill,
        "checkpoint {newest}, published {before_kill}"
    );
    let first = seen[0].incarnation;

    c.start_learner("learner-2", &[&LEARNER[..], &["--resume"]].concat())
        .await;
    collect_weights(
        &weights,
        &mut seen,
        Duration::from_secs(60),
        &mut c.all(),
        "three versions of the resumed learner",
        |w| w.incarnation != first && w.version >= before_kill + 3,
    )
    .await;
    assert_versions_unique_and_rising(&seen);
    let first_max = seen
        .iter()
        .filter(|w| w.incarnation == first)
        .map(|w| w.version)
        .max()
        .unwrap();
    let resumed: Vec<&PolicyWeights> = seen.iter().filter(|w| w.incarnation != first).collect();
    assert!(
        resumed[0].version > first_max,
        "the resumed learner published version {} after {first_max} had been published",
        resumed[0].version
    );
    // The resumed learner's checkpoints carry its incarnation.
    let ckpts = checkpoints(&run_dir);
    assert!(
        ckpts
            .iter()
            .filter(|k| k.version > first_max)
            .all(|k| k.incarnation == resumed[0].incarnation),
        "{:?}",
        ckpts
            .iter()
            .map(|k| (k.version, k.incarnation))
            .collect::<Vec<_>>()
    );
    c.stop_and_check_whole("learner-2", "a learner kill and resume")
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_learner_beside_a_running_one_is_refused() {
    let mut c = Cluster::builder("two-learners")
        .router()
        .learner(&LEARNER)
        .start()
        .await;
    let run_dir = c.run_dir();
    let session = c.client().await;
    let weights = c.subscribe(&session, "weights").await;
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    let mut seen = Vec::new();
    collect_weights(
        &weights,
        &mut seen,
        Duration::from_secs(60),
        &mut c.all(),
        "version 5 of the first learner",
        |w| w.version >= 5,
    )
    .await;
    let first_pid = c.proc("learner").pid();
    let survivor = seen[0].incarnation;

    for (name, extra) in [
        ("learner-resume", &["--resume"][..]),
        ("learner-fresh", &[]),
    ] {
        c.start_learner(name, &[&LEARNER[..], extra].concat()).await;
        let mut second = c.take(name);
        let status = second.wait_exit(Duration::from_secs(20)).await;
        let stderr = second.stderr();
        assert!(
            status.is_some_and(|s| !s.success()),
            "{name} was not refused: {status:?}\n{}",
            second.report()
        );
        assert!(
            stderr.contains("another learner already trains run")
                && stderr.contains(&format!("pid {first_pid}")),
            "{name}'s refusal does not name the running learner (pid {first_pid}):\n{stderr}"
        );
    }
    let at_refusal = seen.last().unwrap().version;
    collect_weights(
        &weights,
        &mut seen,
        Duration::from_secs(60),
        &mut c.all(),
        "the first learner training on",
        |w| w.version >= at_refusal + 3,
    )
    .await;
    assert_versions_unique_and_rising(&seen);
    assert!(seen.iter().all(|w| w.incarnation == survivor));
    let ckpts = checkpoints(&run_dir);
    assert!(!ckpts.is_empty());
    assert!(
        ckpts.iter().all(|k| k.incarnation == survivor),
        "a checkpoint of another incarnation"
    );
    c.stop_and_check_whole("learner", "two refused learners")
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn of_two_learners_started_half_a_second_apart_one_trains() {
    let mut c = Cluster::builder("twins").router().start().await;
    let run_dir = c.run_dir();
    let session = c.client().await;
    let weights = c.subscribe(&session, "weights").await;
    c.start_learner("l1", &LEARNER).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    c.start_learner("l2", &LEARNER).await;
    // Exactly one exits, refused, within a few seconds.
    let deadline = Instant::now() + Duration::from_secs(20);
    let refused = loop {
        let gone: Vec<&str> = ["l1", "l2"]
            .into_iter()
            .filter(|n| c.proc(n).exited().is_some())
            .collect();
        if let [one] = gone[..] {
            break one;
        }
        assert!(gone.is_empty(), "both learners exited\n{}", c.reports());
        assert!(
            Instant::now() < deadline,
            "neither learner was refused\n{}",
            c.reports()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let survivor_name = if refused == "l1" { "l2" } else { "l1" };
    let mut loser = c.take(refused);
    let status = loser.wait_exit(Duration::from_secs(5)).await;
    assert!(status.is_some_and(|s| !s.success()), "{}", loser.report());
    let survivor_pid = c.proc(survivor_name).pid();
    assert!(
        loser.stderr().contains(&format!("pid {survivor_pid}")),
        "the refusal does not name the other learner:\n{}",
        loser.report()
    );
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    let mut seen = Vec::new();
    collect_weights(
        &weights,
        &mut seen,
        Duration::from_secs(60),
        &mut c.all(),
        "the surviving learner's version 6",
        |w| w.version >= 6,
    )
    .await;
    assert_versions_unique_and_rising(&seen);
    let survivor = seen.last().unwrap().incarnation;
    assert!(seen.iter().all(|w| w.incarnation == survivor));
    let ckpts = checkpoints(&run_dir);
    assert!(!ckpts.is_empty());
    assert!(
        ckpts.iter().all(|k| k.incarnation == survivor),
        "a checkpoint of the refused learner's incarnation"
    );
    c.stop_and_check_whole(survivor_name, "a learner refused at the start")
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_duplicate_worker_id_is_refused_and_dead_workers_are_not_listed() {
    let mut c = Cluster::builder("workers")
        .learner(&["--batch-size", "2048"])
        .start()
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    c.start_actor("w0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    c.wait_alive(&session, "actor", 1).await;
    let w0_pid = c.proc("w0").pid();

    // The same id again, as a separate process (its own name in the cluster).
    let args = c.args(Role::Actor, "w0", &QUICK_ACTOR);
    let mut dup = Proc::spawn("w0-again", c.dir.path(), &args);
    let status = dup.wait_exit(Duration::from_secs(20)).await;
    assert!(
        status.is_some_and(|s| !s.success()),
        "a second actor w0 was accepted: {status:?}\n{}",
        dup.report()
    );
    let stderr = dup.stderr();
    assert!(
        stderr.contains("\"w0\"") && stderr.contains(&format!("pid {w0_pid}")),
        "the refusal does not name the id and the other process (pid {w0_pid}):\n{stderr}"
    );
    c.proc("w0").check_alive().unwrap();

    c.start_actor("w1", &[&QUICK_ACTOR[..], &["--seed", "2"]].concat());
    wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "both workers in workers_seen",
        |_, m| m.workers_seen == ["w0", "w1"],
    )
    .await
    .unwrap();
    c.kill("w1");
    wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "the killed worker gone from workers_seen",
        |_, m| m.workers_seen == ["w0"],
    )
    .await
    .unwrap();
}

/// A learner that cannot see the running one's claim (its own Zenoh network: another
/// port, no scouting) but shares its run directory is refused by the directory's lock,
/// names the holder, and writes nothing; the first trains on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_on_another_network_is_refused_by_the_run_directory_lock() {
    let mut c = Cluster::builder("lock").learner(&LEARNER).start().await;
    let session = c.client().await;
    c.wait_alive(&session, "learner", 1).await;
    let first_pid = c.proc("learner").pid();
    let lock = c.run_dir().join("learner.lock");
    assert!(lock.is_file(), "no {}", lock.display());
    let before = std::fs::read(&lock).unwrap();

    let other = endpoint(free_port());
    let run = c.run.clone();
    let args = [
        &[
            "learner",
            "--run",
            &run,
            "--listen",
            &other,
            "--runs-dir",
            c.runs_str(),
            "--resume",
        ][..],
        &LEARNER,
    ]
    .concat();
    let out = run_polyc(c.dir.path(), &args, Duration::from_secs(60));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the second learner ran:\n{stderr}");
    assert!(
        stderr.contains("another learner holds the lock on run directory")
            && stderr.contains(&format!("pid {first_pid}")),
        "the refusal does not name the lock's holder (pid {first_pid}):\n{stderr}"
    );
    assert_eq!(
        std::fs::read(&lock).unwrap(),
        before,
        "the lock file changed"
    );
    c.proc("learner").check_alive().unwrap();
    c.stop_and_check_whole("learner", "a learner refused by the lock")
        .await;
}
