//! The secure profile of `deploy/secure/`, for real: `make-certs.sh` generates a CA and
//! the roles' identities into a temp dir, `polyc router` runs the profile's router
//! config (TLS only, mutual TLS, user/password, access control), and clients connect on
//! loopback with one role's identity, with a forged one, or with none.
//!
//! - A stranger cannot open a session: plain TCP, TLS without a client certificate, a
//!   certificate without a password, a wrong password, a certificate from another CA.
//! - An actor's identity cannot publish `weights`, `checkpoints`, `certificates/**`, …,
//!   answer a `get` on them, or pass for a learner: the roles allowed to read those keys
//!   see none of it, while the actor's own `transitions/<worker>` arrive.
//! - A dashboard's identity reads certificates (subscriber and `get`) and can write
//!   nothing at all.
//! - Training (router, learner, certifier, two actors, every one a `polyc` process with
//!   its role's `--zenoh-config`) reaches "solved" (deterministic evaluation of a
//!   checkpoint ≥ the env's solved return) and certificates arrive; the Python dashboard
//!   (`examples/dashboard.py --zenoh-config …`) shows one with the dashboard identity.
//!
//! Every denial is checked against a positive control on the same keys, so a profile
//! that let nothing through at all would fail too.

use polyc_tests::secure::*;
use polyc_tests::*;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::sample::{Sample, SampleKind};
use zenoh::Session;

/// A router on the profile, listening on `tls/127.0.0.1:<port>`.
async fn start_router(dir: &Path, out: &Path, port: u16) -> Proc {
    let cfg = role_config(out, "router");
    let mut router = Proc::spawn(
        "router",
        dir,
        &[
            "router",
            "--zenoh-config",
            cfg.to_str().unwrap(),
            "--listen",
            &tls_endpoint(port),
        ],
    );
    wait_listening(port, Duration::from_secs(20), &mut [&mut router])
        .await
        .unwrap();
    router
}

/// One sample an observer session received: (observer, key, kind, payload).
type Observed = (String, String, SampleKind, String);

/// What the observer sessions received.
#[derive(Clone, Default)]
struct Seen(Arc<Mutex<Vec<Observed>>>);

impl Seen {
    fn push(&self, who: &str, s: &Sample) {
        let payload = String::from_utf8_lossy(&s.payload().to_bytes()).into_owned();
        self.0.lock().unwrap().push((
            who.to_string(),
            s.key_expr().as_str().to_string(),
            s.kind(),
            payload,
        ));
    }
    fn has(&self, who: &str, key: &str, payload: &str) -> bool {
        self.0
            .lock()
            .unwrap()
            .iter()
            .any(|(w, k, _, p)| w == who && k == key && p == payload)
    }
    /// Everything an attacker could have caused: payloads marked `evil`, and deletes
    /// (no legitimate session deletes anything).
    fn evil(&self) -> Vec<Observed> {
        self.0
            .lock()
            .unwrap()
            .iter()
            .filter(|(_, _, kind, p)| p.contains("evil") || *kind == SampleKind::Delete)
            .cloned()
            .collect()
    }
}

/// Subscribes `session` (labelled `who`) to each of `keys`, recording into `seen`.
async fn observe(
    session: &Session,
    who: &str,
    keys: &[String],
    seen: &Seen,
) -> Vec<zenoh::pubsub::Subscriber<()>> {
    let mut subs = Vec::new();
    for k in keys {
        let (seen, label) = (seen.clone(), who.to_string());
        subs.push(
            session
                .declare_subscriber(k.clone())
                .callback(move |s| seen.push(&label, &s))
                .await
                .unwrap_or_else(|e| panic!("{who} subscribing to {k}: {e}")),
        );
    }
    subs
}

/// Puts `payload` on `key` from `session` until `who` has seen it (subscriptions
/// propagate through the router asynchronously), for at most 10 s.
async fn put_until_seen(session: &Session, key: &str, payload: &str, seen: &Seen, who: &str) {
    let started = Instant::now();
    while !seen.has(who, key, payload) {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "{who} never saw {payload:?} on {key}: the profile denies what it should allow"
        );
        session.put(key, payload).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The payloads of the replies to a `get` on `key`.
async fn get_payloads(session: &Session, key: &str) -> Vec<String> {
    let replies = session
        .get(key)
        // Every matching queryable, not the one Zenoh would pick: an impostor's answer
        // must not hide behind the legitimate one.
        .target(zenoh::query::QueryTarget::All)
        .timeout(Duration::from_secs(3))
        .await
        .unwrap();
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            out.push(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned());
        }
    }
    out
}

/// A queryable on `key` that answers every query with `payload`.
async fn answer(
    session: &Session,
    key: &str,
    payload: &'static str,
) -> zenoh::query::Queryable<()> {
    let k = key.to_string();
    session
        .declare_queryable(key)
        .callback(move |q| {
            let k = k.clone();
            tokio::spawn(async move {
                let _ = q.reply(k, payload).await;
            });
        })
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_without_credentials_cannot_open_a_session() {
    let dir = TestDir::new("secure-strangers");
    let out = make_certs(&dir.path().join("certs")).unwrap();
    // A second, unrelated CA: its certificates carry the right names but no trust.
    let other = make_certs(&dir.path().join("other-ca")).unwrap();
    let port = free_port();
    let mut router = start_router(dir.path(), &out, port).await;
    let tls = tls_endpoint(port);
    let actor_pw = std::fs::read_to_string(out.join("actor/password")).unwrap();
    let actor_pw = actor_pw.trim();
    let path = |p: &Path| serde_json::to_string(p.to_str().unwrap()).unwrap();

    let mut attempts: Vec<(&str, zenoh::Config)> = Vec::new();
    // The stranger: a plain client, no TLS, no credentials; and one that even
    // has the actor's password, over TCP.
    let mut c = zenoh::Config::default();
    give_up_after_5s(&mut c, &endpoint(port)).unwrap();
    attempts.push(("plain TCP, no credentials", c.clone()));
    set(&mut c, "transport/auth/usrpwd/user", "\"actor\"").unwrap();
    set(
        &mut c,
        "transport/auth/usrpwd/password",
        &format!("{actor_pw:?}"),
    )
    .unwrap();
    attempts.push(("plain TCP with the actor's password", c));
    // TLS that trusts the router but presents no client certificate.
    let mut c = zenoh::Config::default();
    give_up_after_5s(&mut c, &tls).unwrap();
    set(
        &mut c,
        "transport/link/tls/root_ca_certificate",
        &path(&out.join("actor/ca.pem")),
    )
    .unwrap();
    set(&mut c, "transport/auth/usrpwd/user", "\"actor\"").unwrap();
    set(
        &mut c,
        "transport/auth/usrpwd/password",
        &format!("{actor_pw:?}"),
    )
    .unwrap();
    attempts.push(("TLS without a client certificate", c));
    // The actor's certificate and key, but no password, or a wrong one.
    let mut c = config_as(&out, "actor", port).unwrap();
    set(&mut c, "transport/auth/usrpwd", "{}").unwrap();
    attempts.push(("the actor's certificate without a password", c));
    let mut c = config_as(&out, "actor", port).unwrap();
    set(
        &mut c,
        "transport/auth/usrpwd/password",
        "\"0123456789abcdef\"",
    )
    .unwrap();
    attempts.push(("the actor's certificate with a wrong password", c));
    // A certificate with CN "actor" from another CA, with the real actor password.
    let mut c = config_as(&other, "actor", port).unwrap();
    set(
        &mut c,
        "transport/link/tls/root_ca_certificate",
        &path(&out.join("actor/ca.pem")),
    )
    .unwrap();
    set(
        &mut c,
        "transport/auth/usrpwd/password",
        &format!("{actor_pw:?}"),
    )
    .unwrap();
    attempts.push(("a certificate named actor from another CA", c));

    for (what, c) in attempts {
        let t = Instant::now();
        match open(c).await {
            Ok(s) => panic!(
                "{what}: the session opened ({})\n{}",
                s.zid(),
                router.report()
            ),
            Err(e) => eprintln!(
                "{what}: refused after {:.1} s ({})",
                t.elapsed().as_secs_f64(),
                e.to_string().lines().next().unwrap_or("")
            ),
        }
    }
    // The control: every role's own identity opens a session.
    for role in ["learner", "certifier", "actor", "dashboard"] {
        let s = session_as(&out, role, port)
            .await
            .unwrap_or_else(|e| panic!("{role}: {e:#}\n{}", router.report()));
        s.close().await.unwrap();
    }
    router.check_alive().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_cannot_publish_weights_certificates_or_pass_for_a_learner() {
    let dir = TestDir::new("secure-actor");
    let out = make_certs(&dir.path().join("certs")).unwrap();
    let port = free_port();
    let mut router = start_router(dir.path(), &out, port).await;
    let run = unique_run("secure");
    let k = |s: &str| format!("polyc/{run}/{s}");

    // Observers, each with the rights of the role that reads those keys: a dashboard
    // (reads everything), a second actor (weights), the learner (transitions,
    // counterexamples), the certifier (checkpoints).
    let seen = Seen::default();
    let dash = session_as(&out, "dashboard", port).await.unwrap();
    let victim = session_as(&out, "actor", port).await.unwrap();
    let learner = session_as(&out, "learner", port).await.unwrap();
    let certifier = session_as(&out, "certifier", port).await.unwrap();
    let _subs = [
        observe(&dash, "dashboard", &[k("**")], &seen).await,
        observe(&victim, "actor", &[k("weights"), k("status")], &seen).await,
        observe(
            &learner,
            "learner",
            &[
                k("transitions/*"),
                k("counterexamples/**"),
                k("certificates/**"),
            ],
            &seen,
        )
        .await,
        observe(
            &certifier,
            "certifier",
            &[k("checkpoints"), k("status")],
            &seen,
        )
        .await,
    ];

    let actor = session_as(&out, "actor", port).await.unwrap();
    // Controls: what each role may publish reaches its readers.
    put_until_seen(&learner, &k("weights"), "good weights", &seen, "actor").await;
    put_until_seen(
        &learner,
        &k("weights"),
        "good weights 2",
        &seen,
        "dashboard",
    )
    .await;
    put_until_seen(
        &learner,
        &k("checkpoints"),
        "good checkpoint",
        &seen,
        "certifier",
    )
    .await;
    put_until_seen(
        &certifier,
        &k("certificates/1"),
        "good certificate",
        &seen,
        "dashboard",
    )
    .await;
    // The learner waits for the final checkpoint's certificate.
    put_until_seen(
        &certifier,
        &k("certificates/1"),
        "good certificate",
        &seen,
        "learner",
    )
    .await;
    put_until_seen(
        &actor,
        &k("transitions/w0"),
        "good transitions",
        &seen,
        "learner",
    )
    .await;

    // The attack, with a valid actor identity.
    let evil_keys = [
        "weights",
        "checkpoints",
        "certificates/1",
        "certificates/999",
        "pictures/landscape",
        "counterexamples/1",
        "metrics/learner/l0",
        "metrics/eval/l0",
        "status",
    ];
    for key in evil_keys {
        actor
            .put(k(key), format!("evil from an actor on {key}"))
            .await
            .unwrap();
        actor.delete(k(key)).await.unwrap();
    }
    let _evil_weights = answer(&actor, &k("weights"), "evil weights reply").await;
    let _evil_certs = answer(&actor, &k("certificates/**"), "evil certificate reply").await;
    let _evil_token = actor
        .liveliness()
        .declare_token(k("alive/learner/impostor"))
        .await
        .unwrap();
    let _own_token = actor
        .liveliness()
        .declare_token(k("alive/actor/w0"))
        .await
        .unwrap();
    // A session of the actor's certificate with the learner's user and password is
    // no one: not even an actor's transitions pass.
    let mut mixed = config_as(&out, "actor", port).unwrap();
    let learner_pw = std::fs::read_to_string(out.join("learner/password")).unwrap();
    set(&mut mixed, "transport/auth/usrpwd/user", "\"learner\"").unwrap();
    set(
        &mut mixed,
        "transport/auth/usrpwd/password",
        &format!("{:?}", learner_pw.trim()),
    )
    .unwrap();
    let mixed = open(mixed).await.unwrap();
    for key in ["weights", "transitions/w9"] {
        mixed
            .put(k(key), format!("evil from a mixed identity on {key}"))
            .await
            .unwrap();
    }
    // A barrier: a put the actor may make, on the same link after the denied ones,
    // arrives after them.
    put_until_seen(&actor, &k("transitions/w0"), "barrier", &seen, "dashboard").await;
    put_until_seen(&actor, &k("transitions/w0"), "barrier", &seen, "learner").await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    let evil = seen.evil();
    assert!(
        evil.is_empty(),
        "an actor's identity got through: {evil:#?}"
    );

    // Queries go to the learner's and certifier's answers only.
    let _good_weights = answer(&learner, &k("weights"), "good weights reply").await;
    let _good_certs = answer(&certifier, &k("certificates/**"), "good certificate reply").await;
    let started = Instant::now();
    let (w, c) = loop {
        let w = get_payloads(&victim, &k("weights")).await;
        let c = get_payloads(&dash, &k("certificates/**")).await;
        if (w.iter().any(|p| p.starts_with("good")) && c.iter().any(|p| p.starts_with("good")))
            || started.elapsed() > Duration::from_secs(10)
        {
            break (w, c);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(w, ["good weights reply"], "an actor's get of the weights");
    assert_eq!(
        c,
        ["good certificate reply"],
        "a dashboard's get of the certificates"
    );

    // Liveliness: the actor's own token is visible, the impostor learner token is not.
    let tokens = wait_tokens(
        &dash,
        &k("alive/**"),
        Duration::from_secs(10),
        &mut [&mut router],
        "the actor's own token",
        |t| t.contains(&k("alive/actor/w0")),
    )
    .await
    .unwrap();
    assert_eq!(
        tokens,
        [k("alive/actor/w0")],
        "liveliness tokens a dashboard sees"
    );

    router.check_alive().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dashboard_reads_certificates_and_cannot_publish_anything() {
    let dir = TestDir::new("secure-dashboard");
    let out = make_certs(&dir.path().join("certs")).unwrap();
    let port = free_port();
    let mut router = start_router(dir.path(), &out, port).await;
    let run = unique_run("secure");
    let k = |s: &str| format!("polyc/{run}/{s}");

    let seen = Seen::default();
    let dash = session_as(&out, "dashboard", port).await.unwrap();
    let other_dash = session_as(&out, "dashboard", port).await.unwrap();
    let actor = session_as(&out, "actor", port).await.unwrap();
    let learner = session_as(&out, "learner", port).await.unwrap();
    let certifier = session_as(&out, "certifier", port).await.unwrap();
    // The writer is a session of its own: a session's own subscribers get its puts
    // locally, before any access control, and would prove nothing.
    let attacker = session_as(&out, "dashboard", port).await.unwrap();
    let _subs = [
        observe(
            &dash,
            "dashboard",
            &[k("certificates/**"), k("metrics/**")],
            &seen,
        )
        .await,
        observe(&other_dash, "other dashboard", &[k("**")], &seen).await,
        observe(&actor, "actor", &[k("weights"), k("status")], &seen).await,
        observe(
            &learner,
            "learner",
            &[k("transitions/*"), k("counterexamples/**")],
            &seen,
        )
        .await,
        observe(
            &certifier,
            "certifier",
            &[k("checkpoints"), k("status")],
            &seen,
        )
        .await,
    ];

    // Reading: a certificate published by the certifier, and one answered on `get`.
    put_until_seen(
        &certifier,
        &k("certificates/5"),
        "certificate 5",
        &seen,
        "dashboard",
    )
    .await;
    put_until_seen(
        &learner,
        &k("metrics/learner/l0"),
        "metrics",
        &seen,
        "dashboard",
    )
    .await;
    let _answers = answer(&certifier, &k("certificates/**"), "latest certificate").await;
    let started = Instant::now();
    let got = loop {
        let got = get_payloads(&dash, &k("certificates/**")).await;
        if !got.is_empty() || started.elapsed() > Duration::from_secs(10) {
            break got;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(
        got,
        ["latest certificate"],
        "a dashboard's get of the certificates"
    );

    // Writing: every key of the run, puts and deletes, replies to the readers' gets,
    // and a liveliness token.
    for key in [
        "weights",
        "checkpoints",
        "certificates/5",
        "certificates/6",
        "pictures/landscape",
        "counterexamples/5",
        "transitions/w0",
        "metrics/learner/l0",
        "metrics/eval/l0",
        "metrics/actor/w0",
        "status",
    ] {
        attacker
            .put(k(key), format!("evil from a dashboard on {key}"))
            .await
            .unwrap();
        attacker.delete(k(key)).await.unwrap();
    }
    let _evil_weights = answer(&attacker, &k("weights"), "evil weights reply").await;
    let _evil_ckpt = answer(&attacker, &k("checkpoints"), "evil checkpoint reply").await;
    let _token = attacker
        .liveliness()
        .declare_token(k("alive/learner/dashboard"))
        .await
        .unwrap();
    // No barrier is possible from a session that may write nothing: give the denied
    // messages time to arrive if they were going to, and show the paths still work.
    tokio::time::sleep(Duration::from_secs(2)).await;
    put_until_seen(&learner, &k("weights"), "after", &seen, "actor").await;
    put_until_seen(&learner, &k("weights"), "after", &seen, "other dashboard").await;
    put_until_seen(&actor, &k("transitions/w0"), "after", &seen, "learner").await;
    put_until_seen(&learner, &k("checkpoints"), "after", &seen, "certifier").await;
    let w = get_payloads(&actor, &k("weights")).await;
    assert!(
        w.is_empty(),
        "an actor's get of the weights was answered by: {w:?}"
    );
    let c = get_payloads(&certifier, &k("checkpoints")).await;
    assert!(
        c.is_empty(),
        "the certifier's get of checkpoints was answered by: {c:?}"
    );
    let tokens = alive_tokens(&other_dash, &k("alive/**")).await.unwrap();
    assert!(
        tokens.is_empty(),
        "liveliness tokens from a dashboard: {tokens:?}"
    );
    let evil = seen.evil();
    assert!(
        evil.is_empty(),
        "a dashboard's identity got through: {evil:#?}"
    );
    router.check_alive().unwrap();
}

/// The mean return `polyc eval` reports for a checkpoint.
fn eval_mean_return(dir: &Path, ckpt: &Path) -> f64 {
    let out = run_polyc(
        dir,
        &[
            "eval",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--episodes",
            "100",
        ],
        Duration::from_secs(120),
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "polyc eval {}: {}\n{}",
        ckpt.display(),
        stdout,
        String::from_utf8_lossy(&out.stderr)
    );
    // "mean return -171.23 ± 90.12 over 100 episodes (…)"
    stdout
        .split_whitespace()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("unexpected polyc eval output: {stdout}"))
}

/// The Python with `import zenoh` for `examples/dashboard.py`, or `None` (after saying
/// why) to skip that part; under `CI=true` its absence fails the test.
fn python_with_zenoh() -> Option<String> {
    let python = std::env::var("POLYC_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = std::process::Command::new(&python)
        .args(["-c", "import zenoh"])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some(python);
    }
    let why = format!("{python} cannot `import zenoh`");
    assert!(
        std::env::var("CI").map_or(true, |v| v != "true"),
        "CI=true and the Python dashboard cannot run: {why}; set POLYC_PYTHON to a Python \
         with eclipse-zenoh==1.10.2"
    );
    eprintln!("SKIPPED the Python dashboard part: {why} (set POLYC_PYTHON)");
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_reaches_solved_with_every_role_on_the_profile() {
    let dir = TestDir::new("secure-train");
    let out = make_certs(&dir.path().join("certs")).unwrap();
    let port = free_port();
    let tls = tls_endpoint(port);
    let mut router = start_router(dir.path(), &out, port).await;
    let run = unique_run("secure-train");
    let runs = dir.path().join("runs");
    let run_dir = runs.join(&run);
    let runs = runs.to_str().unwrap();
    let cfg = |role: &str| role_config(&out, role).to_str().unwrap().to_string();
    let (lc, cc, ac) = (cfg("learner"), cfg("certifier"), cfg("actor"));

    let dash = session_as(&out, "dashboard", port).await.unwrap();
    let metrics = subscribe(&dash, &format!("polyc/{run}/metrics/learner/*"))
        .await
        .unwrap();
    let certs = subscribe(&dash, &format!("polyc/{run}/certificates/*"))
        .await
        .unwrap();

    let net = |c: &str| {
        vec![
            "--zenoh-config".to_string(),
            c.to_string(),
            "--connect".into(),
            tls.clone(),
        ]
    };
    let spawn = |name: &str, args: Vec<String>| {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        Proc::spawn(name, dir.path(), &args)
    };
    let s = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let mut learner = spawn(
        "learner",
        [
            s(&[
                "learner",
                "--run",
                &run,
                "--runs-dir",
                runs,
                "--checkpoint-every",
                "2",
                // No step budget: on a loaded machine the actors' steps can spend it
                // before the policy solves. Linger: it stays up once done, for the
                // checks below.
                "--max-env-steps",
                "0",
                "--linger",
            ]),
            net(&lc),
        ]
        .concat(),
    );
    let mut certifier = spawn(
        "certifier",
        [
            s(&[
                "certifier",
                "--run",
                &run,
                "--runs-dir",
                runs,
                "--grid",
                "101x101",
                "--mc-trials",
                "200",
            ]),
            net(&cc),
        ]
        .concat(),
    );
    let actor = |w: &str, seed: &str| {
        spawn(
            w,
            [
                s(&["actor", "--run", &run, "--worker", w, "--seed", seed]),
                s(&QUICK_ACTOR),
                net(&ac),
            ]
            .concat(),
        )
    };
    let (mut a1, mut a2) = (actor("w1", "1"), actor("w2", "2"));

    // Both workers' data reaches the learner through the router.
    let (_, m) = wait_json::<proto::status::LearnerMetrics>(
        &metrics,
        Duration::from_secs(120),
        &mut [&mut router, &mut learner, &mut certifier, &mut a1, &mut a2],
        "learner metrics naming both actors",
        |_, m| m.workers_seen.len() == 2,
    )
    .await
    .unwrap();
    assert_eq!(m.workers_seen, ["w1", "w2"], "{m:?}");

    // "Solved": a checkpoint whose deterministic evaluation reaches the env's solved
    // return (Pendulum: −200 over 100 episodes), as `polyc up` and bench/ decide it.
    let solved_return = envs::make("pendulum").unwrap().spec().solved_return;
    let started = Instant::now();
    let mut evaluated = None;
    let mut history = Vec::new();
    let solved = loop {
        for p in [&mut router, &mut learner, &mut certifier, &mut a1, &mut a2] {
            p.check_alive().unwrap();
        }
        if let Some(v) = newest_checkpoint(&run_dir).filter(|v| Some(*v) != evaluated) {
            evaluated = Some(v);
            let ckpt = run_dir.join(format!("checkpoints/ckpt-{v:010}.bin"));
            let r = eval_mean_return(dir.path(), &ckpt);
            history.push((v, r));
            if r >= solved_return {
                break (v, r);
            }
        }
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "not solved within 300 s; (checkpoint version, mean return): {history:?}\n{}",
            reports(&[&learner, &certifier, &a1])
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    eprintln!(
        "solved on the secure profile: checkpoint {} mean return {:.1} after {:.0} s; {history:?}",
        solved.0,
        solved.1,
        started.elapsed().as_secs_f64()
    );

    // Certificates reach a dashboard identity.
    let (key, c) = wait_json::<proto::status::Certificate>(
        &certs,
        Duration::from_secs(120),
        &mut [&mut router, &mut learner, &mut certifier],
        "a certificate",
        |_, _| true,
    )
    .await
    .unwrap();
    assert_eq!(
        key,
        format!("polyc/{run}/certificates/{}", c.checkpoint_version)
    );
    assert_eq!(c.run, run);

    // The stock dashboard, with the dashboard identity.
    if let Some(python) = python_with_zenoh() {
        let script = polyc_tests::compose::repo_root().join("examples/dashboard.py");
        let mut cmd = std::process::Command::new(python);
        cmd.arg(&script)
            .args([
                "--zenoh-config",
                &cfg("dashboard"),
                "--connect",
                &tls,
                "--run",
                &run,
            ])
            .args(["--until-certificate", "--timeout", "60"]);
        let out = run_command(cmd, Duration::from_secs(90));
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "dashboard.py with the dashboard identity: {}\n{stdout}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        let row = stdout
            .lines()
            .find(|l| {
                !l.starts_with("dashboard:") && l.contains(&run) && l.contains(" certificate ")
            })
            .unwrap_or_else(|| {
                panic!("dashboard.py did not show a certificate row of {run}:\n{stdout}")
            });
        eprintln!("dashboard.py with the dashboard identity: {row}");
    }
}
