//! JSON payloads for people and dashboards: certificates and metrics.
//!
//! These are public: `docs/` documents them field by field. Add fields freely (readers
//! ignore unknown ones); renaming or removing one bumps [`CERTIFICATE_SCHEMA_VERSION`].

use serde::{Deserialize, Serialize};

pub const CERTIFICATE_SCHEMA_VERSION: u32 = 3;

/// A learner incarnation ([`crate::Checkpoint::incarnation`]) as JSON carries it and
/// logs show it: 16 lower-case hex digits. A string, since a JSON number above 2^53
/// does not survive JavaScript.
pub fn incarnation_hex(incarnation: u64) -> String {
    format!("{incarnation:016x}")
}

/// Who holds a role's id in a run, answered on `polyc/<run>/claims/<role>/<id>`
/// ([`crate::keys::claim`]): a learner claims the run (one trains it at a time), an
/// actor its worker id. Of two claims the one that [`Claim::precedes`] wins; the other
/// process refuses to go on.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Claim {
    pub run: String,
    /// `learner` or `actor`.
    pub role: String,
    /// The learner's id, or the actor's worker id.
    pub id: String,
    /// A random nonzero number drawn at the process start ([`incarnation_hex`]; for a
    /// learner, the incarnation its weights and checkpoints carry).
    pub incarnation: String,
    /// When the process started, in milliseconds since the Unix epoch.
    pub started_unix_ms: u64,
    /// The same, RFC 3339 UTC, for people.
    pub started: String,
    pub host: String,
    pub pid: u32,
}

impl Claim {
    /// A claim for this process, started now.
    pub fn new(run: &str, role: &str, id: &str, incarnation: u64) -> Self {
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .ok()
            .filter(|h| !h.is_empty())
            .or_else(|| std::env::var("HOSTNAME").ok())
            .unwrap_or_else(|| "unknown-host".into());
        Claim {
            run: run.into(),
            role: role.into(),
            id: id.into(),
            incarnation: incarnation_hex(incarnation),
            started_unix_ms: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_millis() as u64)
                .unwrap_or(0),
            started: rfc3339_now(),
            host,
            pid: std::process::id(),
        }
    }

    /// Whether this claim is older than `other`: it started earlier, or at the same
    /// millisecond with the smaller incarnation. A total order both processes agree on,
    /// so of any two exactly one goes on.
    pub fn precedes(&self, other: &Claim) -> bool {
        (self.started_unix_ms, &self.incarnation) < (other.started_unix_ms, &other.incarnation)
    }

    /// `learner learner-7 (pid 7 on host-a, incarnation …, started …)`, for messages.
    pub fn describe(&self) -> String {
        format!(
            "{} {} (pid {} on {}, incarnation {}, started {})",
            self.role, self.id, self.pid, self.host, self.incarnation, self.started
        )
    }
}

/// The current UTC time as RFC 3339 with whole seconds (`2026-12-17T08:09:32Z`), the
/// form every time stamp in certificates, metrics and status takes.
pub fn rfc3339_now() -> String {
    humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string()
}

/// One axis of a box in state coordinates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub name: String,
    pub low: f64,
    pub high: f64,
    /// An angle whose interval wraps around (`low` and `high` are the same point).
    #[serde(default)]
    pub periodic: bool,
    /// The dynamics never leaves the interval along this axis (e.g. a clipped speed),
    /// so a certified set may touch its ends.
    #[serde(default)]
    pub invariant: bool,
}

fn grid_method() -> String {
    "grid".into()
}

/// What the sampling method states: zero violations among `samples` uniform samples
/// bound the violating measure of the band by `violating_fraction_bound` of the domain
/// with confidence 1 − `beta`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplingReport {
    pub samples: u64,
    pub beta: f64,
    /// ln(1/β) / samples.
    pub violating_fraction_bound: f64,
    /// Samples that fell in B = {c1 ≤ V < c2}.
    pub samples_in_band: u64,
}

/// Lipschitz facts stated in a certificate (state coordinates, Euclidean norm).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LipschitzReport {
    /// Proven bound on V's Lipschitz constant (for the critic: the product of its
    /// layers' spectral norms times the normaliser's largest scale times the observation
    /// map's constant); null when the candidate has none.
    pub candidate_bound: Option<f64>,
    /// The closed-loop one-step map's Lipschitz constant, estimated as the largest
    /// ratio over sampled pairs of nearby states: an assumption, not a proof.
    pub closed_loop_estimate: f64,
    pub closed_loop_pairs: u64,
    /// Bound on the Lipschitz constant of F = L V + a·V implied by the two above:
    /// L_V·(L_f + 1)/Δt + a·L_V (1/s per state unit).
    pub decrease_bound: Option<f64>,
    /// F's largest slope between neighbouring cell centres.
    pub decrease_local_max: f64,
    /// Half a cell's diagonal: every state is this close to a cell centre.
    pub cell_radius: f64,
    /// Strict mode's factor on the measured local slopes.
    pub safety_factor: f64,
    /// Cells per axis at which `decrease_bound` × cell radius would fall below the
    /// median |F|: the ε-net the global bound alone would ask for.
    pub global_bound_grid: Option<Vec<f64>>,
}

/// The outcome of validating the Almost Lyapunov conditions for one checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Certificate {
    pub schema_version: u32,
    pub run: String,
    pub env: String,
    pub checkpoint_version: u64,
    /// SHA-256 (hex) of the checkpoint bytes the certificate was computed on, as the
    /// certifier received or read them: the checkpoint file's digest (`sha256sum`), so
    /// a reader can tell which content a version's certificate is about.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint_sha256: Option<String>,
    /// The incarnation of the learner that wrote the checkpoint ([`incarnation_hex`]):
    /// with `checkpoint_version` it names the weights certified.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint_incarnation: Option<String>,
    /// RFC 3339 UTC.
    pub created: String,
    /// `almost` or `strict`.
    pub mode: String,
    /// `grid` (an ε-net of cells, connected components) or `sampling` (uniform samples,
    /// a statistical bound).
    #[serde(default = "grid_method")]
    pub method: String,
    /// `critic` (the learned V_θ) or another candidate function.
    pub candidate: String,
    /// Certification domain D (state coordinates).
    pub domain: Vec<Interval>,
    /// Cells per axis.
    pub grid: Vec<u64>,
    /// Exponential rate: a cell violates when L V ≥ −a·V.
    pub rate_a: f64,
    /// Largest tolerated violation-component volume (state-space units).
    pub epsilon: f64,
    pub c1: Option<f64>,
    pub c2: Option<f64>,
    pub cells_total: u64,
    pub cells_violating: u64,
    /// Cells of the certified set {V ≤ c2}.
    pub cells_certified: u64,
    /// Violating cells inside B = {c1 ≤ V ≤ c2}.
    pub violations_in_band: u64,
    pub largest_violation_component_volume: f64,
    /// Volume of {V ≤ c2} as a fraction of D.
    pub certified_volume_fraction: f64,
    /// Fraction of D from which the closed loop reaches the equilibrium neighbourhood.
    pub empirical_roa_fraction: f64,
    pub mc_trials: u64,
    /// Fraction of Monte-Carlo trajectories from {V < c2} that stayed in {V ≤ c2} and
    /// reached {V ≤ c1}.
    pub mc_success_fraction: f64,
    /// `validated` or `not_validated`.
    pub verdict: String,
    pub reasons: Vec<String>,
    /// Assumptions the certificate rests on (e.g. the sampled Lipschitz constant).
    pub assumptions: Vec<String>,
    /// The Lipschitz constants behind the grid's spacing and strict mode's margin.
    #[serde(default)]
    pub lipschitz: Option<LipschitzReport>,
    /// The sampling method's statistics (null for the grid method).
    #[serde(default)]
    pub sampling: Option<SamplingReport>,
    /// `sound` (proved over the whole continuum of the set it names, by interval
    /// bounds with outward rounding) or `heuristic` (checked at cell centres or samples,
    /// or under an assumed constant).
    #[serde(default = "heuristic")]
    pub soundness: String,
    /// What the certificate claims and on what it rests, in words.
    #[serde(default)]
    pub claim: String,
    /// The closed loop's fixed points found in D (sound mode enumerates all of them).
    #[serde(default)]
    pub fixed_points: Vec<FixedPoint>,
    /// States where the decrease condition was found false (sound mode: proven at the
    /// point); published for the learner on `counterexamples/<version>`.
    #[serde(default)]
    pub counterexamples: Vec<Counterexample>,
    /// Sound mode's branch-and-bound statistics and the local-stability proof.
    #[serde(default)]
    pub sound: Option<SoundReport>,
    /// Clopper–Pearson lower bound (at `mc_confidence`) on the Monte-Carlo success
    /// probability.
    #[serde(default)]
    pub mc_success_lower_bound: Option<f64>,
    #[serde(default)]
    pub mc_confidence: Option<f64>,
    /// The closed loop simulated from the equilibrium itself: whether the controller
    /// holds the state the certificate is about (null in certificates written before it).
    #[serde(default)]
    pub equilibrium_hold: Option<EquilibriumHold>,
    pub elapsed_s: f64,
}

/// The closed loop simulated from the equilibrium x* with the policy mean, checking the
/// coordinates that define the equilibrium. A trajectory from x* that leaves D proves that
/// no set in D that contains x* is forward invariant, whatever the candidate V: nothing
/// around this equilibrium is certifiable for this controller ("not certifiable here").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EquilibriumHold {
    /// Steps simulated: the certifier's ROA horizon, or fewer when the environment
    /// terminated or the simulation diverged (it runs on past an exit from D).
    pub steps: u64,
    /// The state coordinates checked (`Env::equilibrium_coordinates`): all of them, or the
    /// sub-space the equilibrium is about (the hinge angles of MuJoCo's upright pose).
    pub coordinates: Vec<String>,
    /// Whether the controller held x*: the checked coordinates stayed inside the target
    /// neighbourhood E at every simulated step. Leaving E is no refutation (a trajectory
    /// may come back); leaving D (`left_domain_at`) or terminating is.
    pub held: bool,
    /// Whether the checked coordinates were back in E for the last 20 steps of the
    /// horizon (with no termination): the controller settles near x*, held or not.
    #[serde(default)]
    pub settled: bool,
    /// The first step at which a checked coordinate was outside the target neighbourhood
    /// E (null: never).
    pub left_target_at: Option<u64>,
    /// The first step at which a checked coordinate was outside D (null: never).
    pub left_domain_at: Option<u64>,
    /// The step at which the environment's own termination rule fired (null: never).
    pub terminated_at: Option<u64>,
    /// At `left_domain_at`: each checked coordinate outside its interval of D.
    pub exits: Vec<CoordinateExit>,
    /// Per checked coordinate, the largest |x_k − x*_k| over the steps simulated (the
    /// largest f64 when the simulation diverged).
    pub max_deviation: Vec<f64>,
}

/// One coordinate outside D, where a trajectory left it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CoordinateExit {
    pub name: String,
    /// NaN (written as null) when the simulation diverged.
    #[serde(deserialize_with = "nan_if_null")]
    pub value: f64,
    pub low: f64,
    pub high: f64,
}

fn heuristic() -> String {
    "heuristic".into()
}

/// serde_json writes a non-finite `f64` as `null`; this reads `null` back as NaN, so a
/// certificate that does not validate (no ellipsoid: NaN contraction) parses again.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// A fixed point of the closed loop, x = F(x), isolated in a small box.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FixedPoint {
    /// Newton-refined estimate (state coordinates).
    pub state: Vec<f64>,
    /// A box that holds the fixed point (and, when `proven`, exactly one).
    pub box_low: Vec<f64>,
    pub box_high: Vec<f64>,
    /// Bounds on V over that box (`null` in JSON when unbounded).
    #[serde(deserialize_with = "nan_if_null")]
    pub v_low: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub v_high: f64,
    /// `equilibrium` (the one the certificate is about), `stable`, `saddle`,
    /// `unstable` (from the eigenvalues of the closed loop's Jacobian there) or
    /// `unknown`.
    pub kind: String,
    /// Moduli of the Jacobian's eigenvalues at `state`.
    pub eigenvalue_moduli: Vec<f64>,
    /// Existence and uniqueness in the box proven (Krawczyk test); otherwise the box is
    /// one the search could not exclude.
    pub proven: bool,
    /// Whether the box meets the certified set S (never, in a sound certificate, for any
    /// but the equilibrium).
    pub in_certified_set: bool,
}

/// A state where the decrease condition G(x) = V(F(x)) − (1 − aΔt)·V(x) < 0 fails.
/// In sound mode it is the condition the proof checks, that of W = V − v_offset
/// (`SoundReport::v_offset`): G(x) < aΔt·v_offset. With v_offset < 0 (a lower bound of V
/// on the local-stability ellipsoid below V's minimum there), a state may be listed
/// where V's own condition holds, by less than aΔt·|v_offset|.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Counterexample {
    pub state: Vec<f64>,
    pub v: f64,
    /// A rigorous lower bound on the decrease function at `state` (≥ 0: violated); in
    /// sound mode that of W, G(x) − aΔt·v_offset.
    pub g: f64,
}

/// What sound mode computed: the paving, the local-stability proof, the topology of
/// the certified set and the float model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SoundReport {
    /// Boxes whose bounds were computed (every split evaluates two).
    pub boxes_evaluated: u64,
    pub splits: u64,
    /// Leaves of the final paving.
    pub leaves: u64,
    /// Leaves proven inside S (V ≤ c2 on the whole box): the certified volume.
    pub leaves_certified: u64,
    /// Smallest box width allowed per axis.
    pub min_width: Vec<f64>,
    /// V is shifted by this constant (a lower bound of V on E) in the rate condition:
    /// W = V − v_offset ≥ 0 and W(F(x)) < (1 − aΔt)·W(x) on S outside E. NaN (`null`
    /// in JSON) when no ellipsoid was found, as are the two other local numbers below.
    #[serde(deserialize_with = "nan_if_null")]
    pub v_offset: f64,
    /// The local-stability ellipsoid E = {x : ‖R(x − centre)‖₂ ≤ radius}.
    pub local_centre: Vec<f64>,
    /// R, row-major.
    pub local_r: Vec<f64>,
    pub local_radius: f64,
    /// Proven bound on ‖R·J·R⁻¹‖₂ over E (J the closed loop's Jacobian): F contracts E.
    #[serde(deserialize_with = "nan_if_null")]
    pub local_contraction: f64,
    /// The deployed closed loop is driven into this R-norm ball around `local_centre`.
    #[serde(deserialize_with = "nan_if_null")]
    pub local_ultimate_radius: f64,
    /// Bounding box of E.
    pub local_box_low: Vec<f64>,
    pub local_box_high: Vec<f64>,
    /// Topology of the union of certified boxes (2-D domains; null otherwise).
    pub components: Option<u64>,
    pub holes: Option<u64>,
    pub euler_characteristic: Option<i64>,
    /// Whether the set wraps around a periodic axis.
    pub wraps_around: Option<bool>,
    /// The topology of S's proven boxes alone (the fields above are of S ∪ R when the
    /// extension ran): S is the equilibrium's component, so one component.
    #[serde(default)]
    pub sublevel_components: Option<u64>,
    #[serde(default)]
    pub sublevel_holes: Option<u64>,
    /// Bound on |deployed f32 policy action − exact policy action|, per action.
    pub action_error_bound: Vec<f64>,
    /// Absolute widening of each next-state coordinate for the simulator's f64 rounding.
    pub simulator_rounding: f64,
    /// What limited c2, in words.
    pub limited_by: String,
    /// Seconds in the level search and in the fixed-point search.
    pub search_s: f64,
    pub fixed_point_s: f64,
    /// The proven part of the critic's sublevel set S alone, as a fraction of D (the
    /// certificate's `certified_volume_fraction` adds the extension R).
    #[serde(default)]
    pub sublevel_volume_fraction: f64,
    /// The backward-reachability extension R: cells per axis of its uniform grid (0 when
    /// it did not run), cells accepted, the most steps any of them needs to enter S,
    /// whether its time limit cut it short, and its seconds.
    #[serde(default)]
    pub extension_per_axis: u64,
    #[serde(default)]
    pub extension_cells: u64,
    /// Cells whose enclosure of F the extension computed, over all its passes.
    #[serde(default)]
    pub extension_evaluated: u64,
    #[serde(default)]
    pub extension_max_steps: u64,
    #[serde(default)]
    pub extension_truncated: bool,
    #[serde(default)]
    pub extension_s: f64,
    /// The funnel into E: leaves of S near E proven to fall into E (the enclosure of F
    /// over the leaf meets only E and funnel leaves accepted before it), and the most
    /// steps any of them needs to be in E.
    #[serde(default)]
    pub funnel_leaves: u64,
    #[serde(default)]
    pub funnel_max_steps: u64,
    /// The quadratic basin T = {x : ‖R_T(x − local_centre)‖₂ ≤ basin_radius} ⊇ E, proven
    /// when V's minimum near x* lies outside E: ‖R_T(x − x*)‖² falls every step on T \ E,
    /// and the level search works outside T instead of E. 0 when T was not needed.
    #[serde(default)]
    pub basin_radius: f64,
    /// R_T, row-major: E's R, or another Lyapunov factor of the Jacobian at x* when that
    /// reaches farther. Empty when T was not needed.
    #[serde(default)]
    pub basin_r: Vec<f64>,
    /// Boxes covering T \ E with the decrease proven, and the most steps any trajectory
    /// from T needs to be in E.
    #[serde(default)]
    pub basin_boxes: u64,
    #[serde(default)]
    pub basin_max_steps: u64,
}

/// Counterexample states for one checkpoint, published by the certifier on
/// `counterexamples/<version>` (JSON) for the learner's Lyapunov risk.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CounterexampleSet {
    pub run: String,
    pub env: String,
    pub checkpoint_version: u64,
    /// State coordinates, one vector per counterexample.
    pub states: Vec<Vec<f64>>,
    /// Fixed points other than the equilibrium (also states the critic must rank high).
    #[serde(default)]
    pub fixed_points: Vec<Vec<f64>>,
}

impl Certificate {
    pub fn is_validated(&self) -> bool {
        self.verdict == "validated"
    }
}

/// The learner's deterministic evaluation of a policy version, published after every
/// update on `metrics/eval/<learner id>` and appended to the run directory's
/// `eval.jsonl` (while polishing, the frozen policy's): the learning curve when
/// training episodes report no return (every episode started uniformly over the
/// domain), and the figure that decides "solved".
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalMetrics {
    pub run: String,
    pub policy_version: u64,
    /// The learner's env-step count at that version.
    pub env_steps: u64,
    /// Mean and standard deviation of the policy mean's return over `episodes` episodes
    /// from the environment's reset distribution (fixed seeds).
    pub mean_return: f64,
    pub std_return: f64,
    pub episodes: u64,
    /// Seconds the learner spent on this evaluation, between updates; 0 while polishing,
    /// where the message repeats the evaluation the policy was frozen with.
    #[serde(default)]
    pub eval_s: f64,
}

/// The learner's metrics, published after every update on `metrics/learner/<id>`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerMetrics {
    pub run: String,
    /// The learner's incarnation, [`incarnation_hex`].
    pub incarnation: String,
    pub policy_version: u64,
    /// Transitions received (trained on or dropped as stale).
    pub env_steps: u64,
    pub transitions_trained: u64,
    pub dropped_stale: u64,
    pub dropped_malformed: u64,
    /// Batches already applied once (the same worker, incarnation and sequence number:
    /// a network duplicate or a replay), or older than the last 128 of their worker.
    #[serde(default)]
    pub dropped_duplicate: u64,
    /// Writes to the run directory that failed (metrics.jsonl, eval.jsonl, checkpoints):
    /// each is logged as an error; training goes on from memory (a full disk must not
    /// cost the run), but a reader can see the files are behind.
    #[serde(default)]
    pub write_errors: u64,
    pub workers_seen: Vec<String>,
    /// Mean return of the last 100 episodes reported by actors.
    pub mean_return: Option<f64>,
    pub episodes: u64,
    pub steps_per_s: f64,
    pub wall_s: f64,
    pub update_s: f64,
    /// Counterexample sets accepted from the certifier on `counterexamples/<version>`.
    #[serde(default)]
    pub counterexample_sets: u64,
    /// Counterexample states in the learner's buffer (the most recent ones, bounded).
    #[serde(default)]
    pub counterexamples_buffered: u64,
    /// Non-equilibrium fixed points of the newest set, held for the critic's risk.
    #[serde(default)]
    pub fixed_points_buffered: u64,
    /// What the update itself reports (flattened: its fields sit at the top level).
    #[serde(flatten)]
    pub update: UpdateMetrics,
}

/// The figures one update of the learner's algorithm reports, published as part of
/// [`LearnerMetrics`]: the learner's update returns this type and the metrics embed it,
/// so a statistic cannot be computed and then left out of (or mis-copied into) the
/// metrics.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateMetrics {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub lyapunov_risk: f64,
    /// Fraction of batch transitions whose Lie derivative is non-negative.
    pub lie_violation_fraction: f64,
    pub critic_min: f64,
    pub critic_max: f64,
    pub critic_at_equilibrium: f64,
    pub beta: f64,
    /// Mean per-transition risk of the counterexample pairs in this update's last critic
    /// epoch (unweighted); null when none entered the risk.
    #[serde(default)]
    pub counterexample_risk: Option<f64>,
    /// Fraction of those pairs whose decrease condition still fails after this update.
    #[serde(default)]
    pub counterexample_violation_fraction: Option<f64>,
    /// Mean fixed-point hinge max(0, q − V(p)) in this update's last critic epoch.
    #[serde(default)]
    pub fixed_point_risk: Option<f64>,
    /// Off-policy learners (SAC, LAC): the entropy temperature α after this update.
    #[serde(default)]
    pub entropy_coef: Option<f64>,
    /// Off-policy learners: gradient steps this update took.
    #[serde(default)]
    pub gradient_steps: Option<u64>,
    /// POLYC / PPO with `target_kl`: the epoch (from 0) in which the approximate KL
    /// passed 1.5 × target_kl and the policy's steps stopped; null when all ran.
    #[serde(default)]
    pub policy_epochs_stopped_at: Option<u64>,
    /// LAC: the Lagrange multiplier λ ∈ [0, 1] of its decrease constraint after this
    /// update.
    #[serde(default)]
    pub lagrange_multiplier: Option<f64>,
    /// LAC: mean over this update's gradient steps of the constraint's value ΔL =
    /// mean(L(s′, π(s′)) − L(s, a) + α₃·c) (≤ 0 when it holds).
    #[serde(default)]
    pub lyapunov_decrease: Option<f64>,
}

/// Where a run is in its lifecycle (train → polish → certify → done), as the learner
/// publishes it on `status` and records it in every checkpoint, so a resumed learner
/// continues in the phase it was killed in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunPhase {
    /// Policy, value net and critic train on the actors' transitions; the policy is
    /// evaluated after every update.
    #[default]
    Training,
    /// The policy is final (solved or the step budget spent); only the Lyapunov critic
    /// trains, on transitions of that frozen policy.
    Polishing,
    /// The final checkpoint is written; the learner waits for its certificate.
    Certifying,
    /// `summary.json` is written; nothing more happens in this run.
    Done,
}

impl RunPhase {
    pub fn name(self) -> &'static str {
        match self {
            RunPhase::Training => "training",
            RunPhase::Polishing => "polishing",
            RunPhase::Certifying => "certifying",
            RunPhase::Done => "done",
        }
    }
}

/// What a checkpoint says of the run it belongs to, beyond the weights: read from its
/// `counters_json` by anyone (the certifier certifies a `certifying` checkpoint with the
/// heuristic modes too, for the summary). Unknown fields are ignored.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CheckpointPhase {
    #[serde(default)]
    pub phase: RunPhase,
}

/// The run's state, published by the learner on `polyc/<run>/status` (JSON) at every
/// phase change and after every update; a `get` returns the latest. Dashboards and
/// scripts wait for `phase == "done"`, whose message carries the summary.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunStatus {
    pub schema_version: u32,
    pub run: String,
    pub env: String,
    /// The learner's id.
    pub learner: String,
    /// The learner's incarnation, [`incarnation_hex`].
    pub incarnation: String,
    pub phase: RunPhase,
    pub policy_version: u64,
    pub env_steps: u64,
    pub updates: u64,
    /// Transitions per update: an actor collects about batch_size / (live actors) at one
    /// policy version before it waits for newer weights.
    pub batch_size: usize,
    /// Seconds since this learner started (a resumed run counts from its restart).
    pub wall_s: f64,
    /// The newest deterministic evaluation (the stop set): mean and std of the return.
    pub eval_mean_return: Option<f64>,
    pub eval_std_return: Option<f64>,
    /// The return at or above which the environment counts as solved.
    pub solved_return: f64,
    /// Env steps at the first solved evaluation, if any.
    pub solved_at_env_steps: Option<u64>,
    /// Critic-only updates left while polishing.
    pub polish_updates_left: Option<u64>,
    /// The version whose certificate the run waits for (certifying, done).
    pub final_version: Option<u64>,
    /// The learner's Zenoh endpoints (what it listens on), so a client knows where to
    /// connect; empty for a learner that only connects out.
    pub endpoints: Vec<String>,
    /// RFC 3339 UTC.
    pub updated: String,
    /// The run's summary (`summary.json`), once done.
    pub summary: Option<RunSummary>,
}

/// `runs/<run>/summary.json`, also carried by the `done` status.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub run: String,
    pub env: String,
    pub algo: String,
    pub seed: u64,
    /// The final policy's stop-set evaluation reaches the solved return: the criterion
    /// the run stopped on (README: "mean ≥ −200 over 100 evaluation episodes").
    pub solved: bool,
    /// The held-out evaluation of the final policy reaches the solved return too. It is
    /// the unbiased figure: the stop set decided when to stop, so it favours a lucky
    /// update, and a policy just over the line there is often just under it here.
    pub heldout_solved: bool,
    /// The stop set: the deterministic evaluation episodes that decided "solved" after
    /// every update (the same seeds each time, so it favours the luckiest update).
    pub eval_mean_return: f64,
    pub eval_std_return: f64,
    pub eval_episodes: usize,
    /// Held-out: episodes from seeds never used for the stop decision.
    pub heldout_mean_return: f64,
    pub heldout_std_return: f64,
    pub heldout_episodes: usize,
    /// A tracking task's held-out figures (the car, the quadrotor): the test, the
    /// fraction of episodes that passed it, and the errors' RMS; None otherwise.
    #[serde(default)]
    pub heldout_tracking: Option<SummaryTracking>,
    pub env_steps: u64,
    /// Env steps at the first update whose evaluation was solved.
    pub solved_at_env_steps: Option<u64>,
    pub wall_s: f64,
    pub solved_at_wall_s: Option<f64>,
    pub policy_version: u64,
    pub updates: u64,
    pub dropped_stale: u64,
    pub dropped_malformed: u64,
    #[serde(default)]
    pub dropped_duplicate: u64,
    pub checkpoint: Option<String>,
    /// The final certificate (the mode the learner waits for, sound by default): its
    /// verdict, whether it is a proof (`sound`) or `heuristic`, its levels and the
    /// proven volume.
    pub verdict: Option<String>,
    pub soundness: Option<String>,
    pub c1: Option<f64>,
    pub c2: Option<f64>,
    pub certified_volume_fraction: Option<f64>,
    /// Sound mode: the part of the certified volume in the critic's sublevel set S
    /// alone (the rest is the extension R of cells proven to enter S).
    #[serde(default)]
    pub sublevel_volume_fraction: Option<f64>,
    pub empirical_roa_fraction: Option<f64>,
    /// certified_volume_fraction / empirical_roa_fraction.
    pub certified_over_empirical: Option<f64>,
    pub mc_success_fraction: Option<f64>,
    pub mc_success_lower_bound: Option<f64>,
    pub certificate_elapsed_s: Option<f64>,
    /// Sound mode: boxes evaluated and the closed loop's fixed points (kind and V).
    pub boxes_evaluated: Option<u64>,
    pub fixed_points: Vec<SummaryFixedPoint>,
    /// The paper's heuristic validation of the same checkpoint, labelled: almost mode
    /// (cell centres, violation components ≤ ε tolerated) and strict mode (cell
    /// centres with an assumed local-slope margin). Neither is a proof.
    pub heuristic_almost_verdict: Option<String>,
    pub heuristic_almost_certified_volume_fraction: Option<f64>,
    pub heuristic_strict_verdict: Option<String>,
    pub heuristic_strict_certified_volume_fraction: Option<f64>,
}

/// How well the final policy tracked, over the held-out evaluation (`polyc eval`'s
/// tracking report, without the per-episode lists).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SummaryTracking {
    /// The test an episode passes, in words.
    pub test: String,
    pub pass_fraction: f64,
    /// The errors' names (units in the name), their RMS over every state of every
    /// episode, and their largest absolute value.
    pub names: Vec<String>,
    pub rms: Vec<f64>,
    pub max_abs: Vec<f64>,
}

/// A fixed point of the final closed loop, as the summary lists it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SummaryFixedPoint {
    pub kind: String,
    pub state: Vec<f64>,
    #[serde(deserialize_with = "nan_if_null")]
    pub v_low: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub v_high: f64,
    pub in_certified_set: bool,
}

impl RunSummary {
    /// Fills the certificate fields from the final certificate and the heuristic ones
    /// from the heuristic certificates of the same version.
    pub fn set_certificates(
        &mut self,
        cert: Option<&Certificate>,
        almost: Option<&Certificate>,
        strict: Option<&Certificate>,
    ) {
        self.verdict = cert.map(|c| c.verdict.clone());
        self.soundness = cert.map(|c| c.soundness.clone());
        self.c1 = cert.and_then(|c| c.c1);
        self.c2 = cert.and_then(|c| c.c2);
        self.certified_volume_fraction = cert.map(|c| c.certified_volume_fraction);
        self.sublevel_volume_fraction = cert
            .and_then(|c| c.sound.as_ref())
            .map(|s| s.sublevel_volume_fraction);
        self.empirical_roa_fraction = cert.map(|c| c.empirical_roa_fraction);
        self.certified_over_empirical = cert
            .filter(|c| c.empirical_roa_fraction > 0.0)
            .map(|c| c.certified_volume_fraction / c.empirical_roa_fraction);
        self.mc_success_fraction = cert.map(|c| c.mc_success_fraction);
        self.mc_success_lower_bound = cert.and_then(|c| c.mc_success_lower_bound);
        self.certificate_elapsed_s = cert.map(|c| c.elapsed_s);
        self.boxes_evaluated = cert
            .and_then(|c| c.sound.as_ref())
            .map(|s| s.boxes_evaluated);
        self.fixed_points = cert
            .map(|c| {
                c.fixed_points
                    .iter()
                    .map(|f| SummaryFixedPoint {
                        kind: f.kind.clone(),
                        state: f.state.clone(),
                        v_low: f.v_low,
                        v_high: f.v_high,
                        in_certified_set: f.in_certified_set,
                    })
                    .collect()
            })
            .unwrap_or_default();
        self.heuristic_almost_verdict = almost.map(|c| c.verdict.clone());
        self.heuristic_almost_certified_volume_fraction =
            almost.map(|c| c.certified_volume_fraction);
        self.heuristic_strict_verdict = strict.map(|c| c.verdict.clone());
        self.heuristic_strict_certified_volume_fraction =
            strict.map(|c| c.certified_volume_fraction);
    }
}

/// The schema version of [`RunStatus`] (and the summary it carries).
pub const STATUS_SCHEMA_VERSION: u32 = 1;

/// A rollout worker's metrics.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorMetrics {
    pub run: String,
    pub worker: String,
    pub policy_version: u64,
    pub env_steps: u64,
    pub steps_per_s: f64,
    pub batches_sent: u64,
    pub mean_return: Option<f64>,
    pub episodes: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sound certificate that does not validate has no ellipsoid: its NaN local
    /// numbers go out as `null` and must read back.
    #[test]
    fn a_sound_report_without_an_ellipsoid_round_trips() {
        let report = SoundReport {
            boxes_evaluated: 1186,
            splits: 0,
            leaves: 0,
            leaves_certified: 0,
            min_width: vec![0.1, 0.2],
            v_offset: f64::NAN,
            local_centre: vec![],
            local_r: vec![],
            local_radius: 0.0,
            local_contraction: f64::NAN,
            local_ultimate_radius: f64::NAN,
            local_box_low: vec![],
            local_box_high: vec![],
            components: None,
            holes: None,
            euler_characteristic: None,
            wraps_around: None,
            sublevel_components: None,
            sublevel_holes: None,
            action_error_bound: vec![1e-4],
            simulator_rounding: 1e-13,
            limited_by: String::new(),
            search_s: 0.0,
            fixed_point_s: 0.03,
            sublevel_volume_fraction: 0.0,
            extension_per_axis: 0,
            extension_cells: 0,
            extension_evaluated: 0,
            extension_max_steps: 0,
            extension_truncated: false,
            extension_s: 0.0,
            funnel_leaves: 0,
            funnel_max_steps: 0,
            basin_radius: 0.0,
            basin_r: vec![],
            basin_boxes: 0,
            basin_max_steps: 0,
        };
        let json = serde_json::to_value(&report).unwrap();
        assert!(json["local_contraction"].is_null(), "{json}");
        let back: SoundReport = serde_json::from_value(json).unwrap();
        assert!(back.v_offset.is_nan() && back.local_contraction.is_nan());
        assert!(back.local_ultimate_radius.is_nan());
        assert_eq!(back.boxes_evaluated, 1186);
        let fp: FixedPoint = serde_json::from_str(
            r#"{"state":[0.0,0.0],"box_low":[0.0,0.0],"box_high":[0.0,0.0],"v_low":null,
                "v_high":1.0,"kind":"unknown","eigenvalue_moduli":[],"proven":false,
                "in_certified_set":false}"#,
        )
        .unwrap();
        assert!(fp.v_low.is_nan() && fp.v_high == 1.0);
    }
}
