//! A role pointed at an endpoint where nothing listens yet: it says so, waits, and
//! joins once something listens there.

use polyc_tests::*;
use std::time::{Duration, Instant};

/// A worker pointed at an endpoint where nothing listens waits for it (so workers may
/// start before their router), but says so, naming the endpoint, instead of hanging
/// silently.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_waits_for_its_endpoint_says_so_and_joins_later() {
    let mut c = Cluster::builder("unreachable").start().await;
    let ep = c.ep.clone();
    // No --worker: the default id, as a new user's worker has.
    let mut actor = Proc::spawn(
        "actor",
        c.dir.path(),
        &["actor", "--run", &c.run, "--connect", &ep],
    );
    let started = Instant::now();
    while !actor.stderr().contains("still waiting to connect") {
        assert!(
            actor.exited().is_none(),
            "the actor gave up instead of waiting:\n{}",
            actor.report()
        );
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "no word about the unreachable endpoint after 30 s:\n{}",
            actor.report()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert!(actor.stderr().contains(&ep), "{}", actor.report());

    // Once something listens there, the waiting worker connects and is trained on: the
    // learner reaches its step budget only with the worker's transitions.
    // Not waited for: it may reach its budget before a port poll would see it listen.
    let args = c.args(
        Role::Learner,
        "learner",
        &["--batch-size", "1024", "--max-env-steps", "2048"],
    );
    let mut learner = Proc::spawn("learner", c.dir.path(), &args);
    let status = learner.wait_exit(Duration::from_secs(60)).await;
    assert!(
        status.is_some_and(|s| s.success()),
        "the learner did not reach its budget with the late-connecting worker ({status:?}):\n{}",
        reports(&[&learner, &actor])
    );
    actor.kill();
}
