//! The one fixture that starts a run's roles for a test: a scratch directory, a run id,
//! a port, and the `polyc` processes — router, learner, certifier, actors, or `up` —
//! wired together the way the README wires them.
//!
//! ```ignore
//! let mut c = Cluster::builder("distributed")
//!     .learner(&["--checkpoint-every", "2"])
//!     .start()
//!     .await;
//! let session = c.client().await;
//! let metrics = subscribe(&session, &c.key("metrics/learner/*")).await.unwrap();
//! c.start_certifier(&["--grid", "101x101"]).await;
//! c.start_actor("w0", &QUICK_ACTOR);
//! wait_json::<LearnerMetrics>(&metrics, t, &mut c.all(), "an update", |_, _| true).await?;
//! ```
//!
//! Who listens: with [`ClusterBuilder::router`], the router, and every role connects to
//! it with `--connect` only (as the README's router commands do). Without one, the
//! first learner, certifier or `up` started listens and the rest connect to it; a
//! restarted role of that kind (a resumed learner) listens on the same endpoint again.
//! A listening role is waited for until its port accepts connections, so what a test
//! does next (a client session, a subscription) reaches it.

use crate::{endpoint, free_port, reports, unique_run, wait_listening, wait_tokens, Proc, TestDir};
use std::path::PathBuf;
use std::time::Duration;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::Session;

/// A `polyc` subcommand that is one of a run's roles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Router,
    Learner,
    Certifier,
    Actor,
    Up,
}

impl Role {
    fn command(self) -> &'static str {
        match self {
            Role::Router => "router",
            Role::Learner => "learner",
            Role::Certifier => "certifier",
            Role::Actor => "actor",
            Role::Up => "up",
        }
    }
    /// Whether it writes the run directory (and so takes `--runs-dir`).
    fn has_runs_dir(self) -> bool {
        matches!(self, Role::Learner | Role::Certifier | Role::Up)
    }
}

/// What [`Cluster::builder`] will start, in order.
pub struct ClusterBuilder {
    name: String,
    router: bool,
    roles: Vec<(Role, String, Vec<String>)>,
}

impl ClusterBuilder {
    /// A `polyc router` with its REST plugin on a free HTTP port ([`Cluster::rest`]);
    /// every role connects to it.
    pub fn router(mut self) -> Self {
        self.router = true;
        self
    }
    /// `polyc learner` with `args` added.
    pub fn learner(self, args: &[&str]) -> Self {
        self.role(Role::Learner, "learner", args)
    }
    /// `polyc certifier` with `args` added.
    pub fn certifier(self, args: &[&str]) -> Self {
        self.role(Role::Certifier, "certifier", args)
    }
    /// `polyc actor --worker <worker>` with `args` added.
    pub fn actor(self, worker: &str, args: &[&str]) -> Self {
        self.role(Role::Actor, worker, args)
    }
    /// `n` actors as `polyc up` names and seeds them: `actor-<i>`, `--seed <i + 1>`.
    pub fn actors(mut self, n: usize, args: &[&str]) -> Self {
        for i in 0..n {
            let seed = (i + 1).to_string();
            let mut a = vec!["--seed", seed.as_str()];
            a.extend_from_slice(args);
            self = self.role(Role::Actor, &format!("actor-{i}"), &a);
        }
        self
    }
    /// `polyc up --no-progress` with `args` added.
    pub fn up(self, args: &[&str]) -> Self {
        self.role(Role::Up, "up", args)
    }

    fn role(mut self, role: Role, name: &str, args: &[&str]) -> Self {
        let args = args.iter().map(|s| s.to_string()).collect();
        self.roles.push((role, name.to_string(), args));
        self
    }

    /// Starts the router (if any), then each role in the order given; panics (with the
    /// processes' logs) if a listening role does not listen within 20 s.
    pub async fn start(self) -> Cluster {
        let dir = TestDir::new(&self.name);
        let port = free_port();
        let runs = dir.path().join("runs");
        let mut c = Cluster {
            run: unique_run(&self.name),
            port,
            ep: endpoint(port),
            rest: None,
            runs,
            listener: self.router.then_some(Role::Router),
            procs: Vec::new(),
            dir,
        };
        if self.router {
            let hport = free_port();
            let rest = format!("127.0.0.1:{hport}");
            let args = ["router", "--listen", &c.ep, "--rest-http-port", &rest];
            c.procs.push(Proc::spawn("router", c.dir.path(), &args));
            for p in [port, hport] {
                let waited = wait_listening(p, Duration::from_secs(20), &mut c.all()).await;
                if let Err(e) = waited {
                    panic!("{e:#}\n{}", c.reports());
                }
            }
            c.rest = Some(rest);
        }
        for (role, name, args) in &self.roles {
            let args: Vec<&str> = args.iter().map(String::as_str).collect();
            c.start(*role, name, &args).await;
        }
        c
    }
}

/// A run's processes, started by [`Cluster::builder`] or one by one with the `start_*`
/// methods. Every process is killed when the cluster drops (its logs printed if the
/// test is failing), and the directory is kept after a failure.
pub struct Cluster {
    /// The run id, unique to this test.
    pub run: String,
    /// The Zenoh port everyone connects to (the router's, else the listening role's).
    pub port: u16,
    /// `tcp/127.0.0.1:<port>`.
    pub ep: String,
    /// The router's REST plugin, `127.0.0.1:<http port>`, with a router.
    pub rest: Option<String>,
    /// `<dir>/runs`, every role's `--runs-dir`.
    pub runs: PathBuf,
    listener: Option<Role>,
    procs: Vec<Proc>,
    // Last: the processes are killed before their directory goes.
    pub dir: TestDir,
}

impl Cluster {
    /// A cluster named `name` (its directory prefix and run id prefix) with no roles yet.
    pub fn builder(name: &str) -> ClusterBuilder {
        ClusterBuilder {
            name: name.to_string(),
            router: false,
            roles: Vec::new(),
        }
    }

    /// `polyc/<run>/<suffix>`.
    pub fn key(&self, suffix: &str) -> String {
        format!("polyc/{}/{suffix}", self.run)
    }

    /// `<runs>/<run>`, the run directory.
    pub fn run_dir(&self) -> PathBuf {
        self.runs.join(&self.run)
    }

    /// [`Cluster::runs`] as a string, for arguments.
    pub fn runs_str(&self) -> &str {
        self.runs.to_str().expect("the runs dir is UTF-8")
    }

    /// The REST plugin's address; panics without a router.
    pub fn rest(&self) -> &str {
        self.rest.as_deref().expect("a cluster with a router")
    }

    /// Whether a `role` started now listens (else it connects).
    fn listens(&mut self, role: Role) -> bool {
        if role == Role::Actor || self.listener == Some(Role::Router) {
            return false;
        }
        *self.listener.get_or_insert(role) == role
    }

    /// The command line `polyc <role>` gets here, `extra` last: the run, the runs
    /// directory, `--worker <name>` for an actor, `--no-progress` for `up`, and
    /// `--listen` or `--connect` on [`Cluster::ep`] (as it would be started now).
    pub fn args(&mut self, role: Role, name: &str, extra: &[&str]) -> Vec<String> {
        let mut v = vec![role.command().to_string()];
        if role != Role::Router {
            v.extend(["--run".into(), self.run.clone()]);
        }
        if role.has_runs_dir() {
            v.extend(["--runs-dir".into(), self.runs_str().to_string()]);
        }
        match role {
            Role::Actor => v.extend(["--worker".into(), name.to_string()]),
            Role::Up => v.push("--no-progress".into()),
            _ => {}
        }
        let link = if self.listens(role) {
            "--listen"
        } else {
            "--connect"
        };
        v.extend([link.to_string(), self.ep.clone()]);
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    }

    /// Starts `polyc <role>` as process `name` (for an actor, also its worker id), and
    /// if it listens, waits until it does.
    pub async fn start(&mut self, role: Role, name: &str, extra: &[&str]) -> &mut Proc {
        self.start_env(role, name, extra, &[]).await
    }

    /// [`Cluster::start`] with `env` added to the process's environment.
    pub async fn start_env(
        &mut self,
        role: Role,
        name: &str,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> &mut Proc {
        let listens = self.listens(role);
        let args = self.args(role, name, extra);
        assert!(
            self.procs.iter().all(|p| p.name != name),
            "two processes named {name}"
        );
        self.procs
            .push(Proc::spawn_env(name, self.dir.path(), &args, env));
        if listens {
            let port = self.port;
            let waited =
                wait_listening(port, Duration::from_secs(20), &mut self.only(&[name])).await;
            if let Err(e) = waited {
                panic!("{e:#}\n{}", self.reports());
            }
        }
        self.proc(name)
    }

    /// [`Cluster::start`] of a learner named `name`.
    pub async fn start_learner(&mut self, name: &str, extra: &[&str]) -> &mut Proc {
        self.start(Role::Learner, name, extra).await
    }

    /// [`Cluster::start`] of the certifier (process `certifier`).
    pub async fn start_certifier(&mut self, extra: &[&str]) -> &mut Proc {
        self.start(Role::Certifier, "certifier", extra).await
    }

    /// Starts `polyc actor --worker <worker>`; actors never listen, so this does not wait.
    pub fn start_actor(&mut self, worker: &str, extra: &[&str]) -> &mut Proc {
        let args = self.args(Role::Actor, worker, extra);
        self.procs.push(Proc::spawn(worker, self.dir.path(), &args));
        self.proc(worker)
    }

    /// A Zenoh client session connected to [`Cluster::ep`].
    pub async fn client(&self) -> Session {
        crate::client_session(self.port)
            .await
            .unwrap_or_else(|e| panic!("a client session to {}: {e:#}", self.ep))
    }

    /// A FIFO subscriber on [`Cluster::key`]`(suffix)` in `session`.
    pub async fn subscribe(
        &self,
        session: &Session,
        suffix: &str,
    ) -> Subscriber<FifoChannelHandler<Sample>> {
        crate::subscribe(session, &self.key(suffix))
            .await
            .unwrap_or_else(|e| panic!("{e:#}"))
    }

    /// Waits (30 s at most, every process watched) until `session` sees exactly `n`
    /// liveliness tokens under `alive/<role>/**`. A role declares its subscribers before
    /// its token, so what is published after this reaches them.
    pub async fn wait_alive(&mut self, session: &Session, role: &str, n: usize) {
        let key = self.key(&format!("alive/{role}/**"));
        let what = format!("{n} liveliness token(s) of the {role}");
        wait_tokens(
            session,
            &key,
            Duration::from_secs(30),
            &mut self.all(),
            &what,
            |t| t.len() == n,
        )
        .await
        .unwrap_or_else(|e| panic!("{e:#}"));
    }

    /// The process named `name`; panics if there is none.
    pub fn proc(&mut self, name: &str) -> &mut Proc {
        let names: Vec<String> = self.procs.iter().map(|p| p.name.clone()).collect();
        self.procs
            .iter_mut()
            .find(|p| p.name == name)
            .unwrap_or_else(|| panic!("no process {name} in the cluster (it has {names:?})"))
    }

    /// Takes the process `name` out of the cluster (to kill it, or to let it exit):
    /// [`Cluster::all`] no longer includes it.
    pub fn take(&mut self, name: &str) -> Proc {
        let i = self
            .procs
            .iter()
            .position(|p| p.name == name)
            .unwrap_or_else(|| panic!("no process {name} in the cluster"));
        self.procs.remove(i)
    }

    /// Kills the process `name` outright (SIGKILL) and drops it from the cluster.
    pub fn kill(&mut self, name: &str) {
        self.take(name).kill();
    }

    /// Every process of the cluster, for the wait helpers to check on.
    pub fn all(&mut self) -> Vec<&mut Proc> {
        self.procs.iter_mut().collect()
    }

    /// The processes named in `names` (in the cluster's order); panics on an unknown name.
    pub fn only(&mut self, names: &[&str]) -> Vec<&mut Proc> {
        for n in names {
            assert!(
                self.procs.iter().any(|p| p.name == *n),
                "no process {n} in the cluster"
            );
        }
        self.procs
            .iter_mut()
            .filter(|p| names.contains(&p.name.as_str()))
            .collect()
    }

    /// The end of a fault test: stops process `name` gracefully (it must exit 0; a
    /// learner writes its final checkpoint) and checks the run directory is whole
    /// ([`crate::assert_run_dir_whole`]) after `what`.
    pub async fn stop_and_check_whole(&mut self, name: &str, what: &str) {
        self.proc(name).stop_cleanly(Duration::from_secs(30)).await;
        crate::assert_run_dir_whole(&self.run_dir(), what);
    }

    /// Every process's report, for failure messages.
    pub fn reports(&self) -> String {
        reports(&self.procs.iter().collect::<Vec<_>>())
    }
}
