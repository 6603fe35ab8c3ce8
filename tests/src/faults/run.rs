//! A whole fault run: namespaces, forwards and agents up, the baseline, every stage of the plan
//! with its convergence measured, a soak to the plan's length, a clean stop, and the report.

use super::agents::{self, Paths, Proc};
use super::check::{self, Expect, Truth};
use super::netns::{Counters, Network};
use super::plan::{Fault, Plan, Stage};
use agent::mapfile::{LoadOptions, SaveOptions, load_map, save_map};
use anyhow::{Context, Result};
use engine::grid::{OccupancyGrid, UNKNOWN};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// How often statuses are read while waiting for convergence, and the processes looked at.
const POLL: Duration = Duration::from_millis(250);
/// How often memory is sampled.
const MEMORY_EVERY: Duration = Duration::from_secs(5);
/// As systemd's `RestartSec` in `deploy/systemd/swarm-agent.service`.
const RESTART_AFTER_FAILURE: Duration = Duration::from_secs(5);
/// The final merged map's known cells may differ from the reference merge at the truth by this
/// share (resampling a rotated map gains or loses cells along its edges).
const MERGED_CELLS_TOLERANCE: f64 = 0.03;

/// What a run needs.
#[derive(Debug, Clone)]
pub struct Options {
    /// Binaries and the run's folder.
    pub paths: Paths,
    /// The fixture case (`fixtures/cases/trio_freiburg`).
    pub case_dir: PathBuf,
    /// What to do.
    pub plan: Plan,
    /// Names the namespaces and the swarm: unique per run (put the pid in it).
    pub prefix: String,
    /// Whom each agent names in `--connect`.
    pub connect: ConnectMode,
    /// Seeds the packet delayers' draws (the plan has its own seed).
    pub seed: u64,
    /// Print progress on stderr.
    pub verbose: bool,
}

/// Whom each agent names in `--connect`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
pub enum ConnectMode {
    /// Every other robot, as `deploy/config/static-peers.toml` says. After a partition that
    /// leaves one robot alone this can leave a pair of agents unable to hear each other until
    /// one restarts (see docs/faults.md): the harness's finding, kept runnable.
    All,
    /// Only robots with a smaller index: one TCP connection per pair (Zenoh's gossip finds
    /// the rest), which recovers from every fault tried.
    Lower,
}

/// One stage's figures.
#[derive(Debug, Clone, Serialize)]
pub struct StageResult {
    /// The fault.
    pub fault: String,
    /// How it was made.
    pub emulated: String,
    /// How long it lasted, seconds.
    pub window_s: f64,
    /// From the growth (degraded links) or the heal (disruptions) to convergence, seconds;
    /// `None`: not within the bound.
    pub converged_after_s: Option<f64>,
    /// The bound, seconds.
    pub bound_s: f64,
    /// What was still missing at the bound, if it was reached.
    pub unmet: Vec<String>,
    /// Worst placement error at convergence: metres, degrees.
    pub worst_m: f64,
    /// See `worst_m`.
    pub worst_deg: f64,
    /// Largest change of a peer transform from the baseline's, metres of translation.
    pub moved_from_baseline_m: f64,
    /// Bytes each robot sent and received on its link during the stage.
    pub bytes: Vec<Counters>,
    /// Largest `VmHWM` of each robot's running agent at the stage's end, kilobytes.
    pub peak_rss_kb: Vec<Option<u64>>,
    /// What was measured of the fault itself.
    pub notes: Vec<String>,
    /// A delay stage: one TCP round trip from robot 0 to robot 1 before and with the delay,
    /// milliseconds.
    pub round_trip_ms: Option<[f64; 2]>,
    /// A loss stage: packets the robots sent, dropped and duplicated while it was on.
    pub packets_sent_dropped_duplicated: Option<[u64; 3]>,
}

/// One memory sample.
#[derive(Debug, Clone, Serialize)]
pub struct MemorySample {
    /// Seconds since the run started.
    pub t_s: f64,
    /// The robot.
    pub robot: usize,
    /// Its agent's start count (0: first).
    pub incarnation: usize,
    /// Seconds since this agent started.
    pub age_s: f64,
    /// `VmRSS`, kilobytes.
    pub rss_kb: u64,
    /// `VmHWM`, kilobytes.
    pub hwm_kb: u64,
}

/// The whole run.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The plan run.
    pub plan: Plan,
    /// The first convergence, fault-free.
    pub baseline: StageResult,
    /// Every stage.
    pub stages: Vec<StageResult>,
    /// The run's length, seconds.
    pub total_s: f64,
    /// Memory every few seconds.
    pub memory: Vec<MemorySample>,
    /// Per robot: known cells of its final merged map, and of the reference merge at the truth.
    pub merged_cells: Vec<(usize, usize)>,
    /// Lines of a panic in any agent's stderr.
    pub panics: Vec<String>,
    /// Starts refused (the agent exited at once), with the reason it gave.
    pub refused_starts: Vec<String>,
    /// Everything that went wrong; empty for a good run.
    pub failures: Vec<String>,
}

impl Report {
    /// Whether everything converged, nothing panicked and every check held.
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }
}

/// Per robot: who runs, its process and its map.
struct Swarm {
    // Fields drop in order: the processes go before the namespaces they keep alive.
    agents: Vec<Option<Proc>>,
    forwards: Vec<Proc>,
    delays: Vec<Proc>,
    net: Network,
    options: Options,
    truth: Truth,
    swarm_id: String,
    incarnations: Vec<usize>,
    shares: Vec<f64>,
    /// The revision of each robot's map at the last convergence, with the epoch it was of.
    revisions: BTreeMap<usize, (u64, u64)>,
    baseline: BTreeMap<(usize, usize), [f64; 3]>,
    started: Instant,
    memory: Vec<MemorySample>,
    stderr_files: Vec<PathBuf>,
    refused: Vec<String>,
    failures: Vec<String>,
    /// A start that exited at once, to be tried again at this moment.
    pending_restart: BTreeMap<usize, Instant>,
    sampled_at: Option<Instant>,
    /// What the current stage measured of its fault.
    notes: std::cell::RefCell<Vec<String>>,
    round_trip: std::cell::Cell<Option<[f64; 2]>>,
    loss_counts: std::cell::Cell<Option<[u64; 3]>>,
    /// Packets sent by every robot when the loss rules were set.
    sent_at_loss: u64,
}

/// Runs `options.plan`; the report says how it went (an `Err` only when the harness itself
/// could not run).
pub fn run(options: Options) -> Result<Report> {
    let truth = Truth::load(&options.case_dir, &check::TRIO_ORDER)?;
    let n = options.plan.robots.min(truth.robots());
    std::fs::create_dir_all(&options.paths.run_dir)?;
    for i in 0..n {
        std::fs::create_dir_all(options.paths.out_dir(i))?;
    }
    let net = Network::create(&options.prefix, n)?;
    let mut forwards = Vec::new();
    for i in 0..n {
        forwards.push(agents::spawn_forward(&options.paths, net.ns(i), i)?);
    }
    let mut swarm = Swarm {
        agents: (0..n).map(|_| None).collect(),
        forwards,
        delays: Vec::new(),
        net,
        swarm_id: options.prefix.replace('-', ""),
        truth,
        incarnations: vec![0; n],
        shares: vec![options.plan.join_share; n],
        revisions: BTreeMap::new(),
        baseline: BTreeMap::new(),
        started: Instant::now(),
        memory: Vec::new(),
        stderr_files: Vec::new(),
        refused: Vec::new(),
        failures: Vec::new(),
        pending_restart: BTreeMap::new(),
        sampled_at: None,
        notes: std::cell::RefCell::new(Vec::new()),
        round_trip: std::cell::Cell::new(None),
        loss_counts: std::cell::Cell::new(None),
        sent_at_loss: 0,
        options,
    };
    let result = swarm.run_plan();
    // Whatever happened, stop the agents cleanly and look at what they left.
    let merged_cells = swarm.stop_and_check();
    let (baseline, stages) = result?;
    let mut panics = Vec::new();
    for f in &swarm.stderr_files {
        for line in agents::panics(f) {
            panics.push(format!("{}: {line}", f.display()));
        }
    }
    let mut failures = std::mem::take(&mut swarm.failures);
    failures.extend(panics.iter().cloned());
    for s in std::iter::once(&baseline).chain(&stages) {
        if s.converged_after_s.is_none() {
            failures.push(format!(
                "{}: not converged within {} s: {:?}",
                s.fault, s.bound_s, s.unmet
            ));
        }
    }
    Ok(Report {
        plan: swarm.options.plan.clone(),
        baseline,
        stages,
        total_s: swarm.started.elapsed().as_secs_f64(),
        memory: std::mem::take(&mut swarm.memory),
        merged_cells,
        panics,
        refused_starts: std::mem::take(&mut swarm.refused),
        failures,
    })
}

impl Swarm {
    fn log(&self, what: &str) {
        if self.options.verbose {
            eprintln!("[{:7.1} s] {what}", self.started.elapsed().as_secs_f64());
        }
    }

    fn n(&self) -> usize {
        self.agents.len()
    }

    fn running(&self) -> Vec<usize> {
        (0..self.n())
            .filter(|&i| self.agents.get(i).is_some_and(Option::is_some))
            .collect()
    }

    /// Writes robot `i`'s map: the left `share` of its columns known, the rest unknown (a
    /// robot that has explored that far).
    fn write_map(&mut self, i: usize, share: f64) -> Result<()> {
        let full = self.truth.map(i).context("no such robot")?;
        let grid = partial(full, share);
        save_map(
            &grid,
            &self.options.paths.map_file(i),
            &SaveOptions {
                mode: agent::mapfile::MapMode::Trinary,
            },
        )?;
        if let Some(s) = self.shares.get_mut(i) {
            *s = share;
        }
        Ok(())
    }

    fn start(&mut self, i: usize) -> Result<()> {
        let others: Vec<usize> = match self.options.connect {
            ConnectMode::All => (0..self.n()).filter(|&j| j != i).collect(),
            ConnectMode::Lower => (0..i).collect(),
        };
        let inc = self.incarnations.get(i).copied().unwrap_or(0);
        let p = agents::spawn_agent(
            &self.options.paths,
            self.net.ns(i),
            &self.swarm_id,
            i,
            &others,
            inc,
        )?;
        self.stderr_files.push(p.stderr.clone());
        if let Some(slot) = self.agents.get_mut(i) {
            *slot = Some(p);
        }
        if let Some(c) = self.incarnations.get_mut(i) {
            *c += 1;
        }
        self.log(&format!("r{i} started (start {})", inc + 1));
        Ok(())
    }

    fn kill(&mut self, i: usize) -> Result<()> {
        if let Some(mut p) = self.agents.get_mut(i).and_then(Option::take) {
            p.kill()?;
        }
        self.log(&format!("r{i} killed (SIGKILL)"));
        Ok(())
    }

    /// Memory, unexpected exits, restarts that are due.
    fn watch(&mut self) -> Result<()> {
        let now = Instant::now();
        let t_s = (now - self.started).as_secs_f64();
        let mut exited = Vec::new();
        let sample = self
            .sampled_at
            .is_none_or(|t| now.duration_since(t) >= MEMORY_EVERY);
        if sample {
            self.sampled_at = Some(now);
        }
        for i in 0..self.n() {
            let inc = self
                .incarnations
                .get(i)
                .copied()
                .unwrap_or(1)
                .saturating_sub(1);
            let Some(p) = self.agents.get_mut(i).and_then(Option::as_mut) else {
                continue;
            };
            if let Some(exit) = p.exited()? {
                exited.push((i, exit, p.started.elapsed(), p.stderr.clone()));
                continue;
            }
            if let Some((rss_kb, hwm_kb)) = agents::memory_kb(p.pid()).filter(|_| sample) {
                self.memory.push(MemorySample {
                    t_s,
                    robot: i,
                    incarnation: inc,
                    age_s: p.started.elapsed().as_secs_f64(),
                    rss_kb,
                    hwm_kb,
                });
            }
        }
        for (i, exit, age, stderr) in exited {
            if let Some(slot) = self.agents.get_mut(i) {
                *slot = None;
            }
            let last = std::fs::read_to_string(&stderr)
                .unwrap_or_default()
                .lines()
                .rfind(|l| l.contains("error") || l.contains("ERROR"))
                .unwrap_or_default()
                .to_owned();
            if age < Duration::from_secs(15) {
                // As systemd would: restart after RestartSec.
                self.refused.push(format!(
                    "r{i} exited {:.1} s after its start ({exit}): {last}",
                    age.as_secs_f64()
                ));
                self.pending_restart.insert(i, now + RESTART_AFTER_FAILURE);
                self.log(&format!("r{i} refused to start: {last}"));
            } else {
                self.failures
                    .push(format!("r{i} exited unexpectedly ({exit}): {last}"));
                self.pending_restart.insert(i, now + RESTART_AFTER_FAILURE);
            }
        }
        let due: Vec<usize> = self
            .pending_restart
            .iter()
            .filter(|(_, at)| **at <= now)
            .map(|(i, _)| *i)
            .collect();
        for i in due {
            self.pending_restart.remove(&i);
            self.start(i)?;
        }
        Ok(())
    }

    fn sleep(&mut self, d: Duration) -> Result<()> {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.watch()?;
            std::thread::sleep(POLL.min(end.saturating_duration_since(Instant::now())));
        }
        Ok(())
    }

    fn counters(&self) -> Vec<Counters> {
        (0..self.n())
            .map(|i| self.net.counters(i).unwrap_or_default())
            .collect()
    }

    /// Polls until converged or `bound` passed since `from`; `grew`: robots whose map grew.
    fn converge(
        &mut self,
        from: Instant,
        bound: Duration,
        grew: &[usize],
    ) -> Result<(Option<f64>, Vec<String>, check::Agreement)> {
        let mut unmet = Vec::new();
        loop {
            self.watch()?;
            let running = self.running();
            let mut statuses = BTreeMap::new();
            for &i in &running {
                match agents::status(&self.options.paths, i) {
                    Ok(s) => {
                        statuses.insert(i, s);
                    }
                    Err(e) => unmet.push(format!("r{i}: {e:#}")),
                }
            }
            let mut expect = Expect::default();
            for (&i, s) in &statuses {
                expect.epochs.insert(i, s.map_epoch);
            }
            for &i in &running {
                expect.epochs.entry(i).or_insert(u64::MAX);
            }
            for &g in grew {
                if let (Some(&(epoch, rev)), Some(&now_epoch)) =
                    (self.revisions.get(&g), expect.epochs.get(&g))
                {
                    if epoch == now_epoch {
                        expect.newer_than.insert(g, rev);
                    }
                }
            }
            let pending =
                !self.pending_restart.is_empty() || running.len() < self.expected_running();
            match check::verdict(&statuses, &expect, &self.truth) {
                Ok(a) if !pending && unmet.is_empty() => {
                    for (&r, &rev) in &a.revisions {
                        if let Some(&e) = expect.epochs.get(&r) {
                            self.revisions.insert(r, (e, rev));
                        }
                    }
                    return Ok((Some(from.elapsed().as_secs_f64()), Vec::new(), a));
                }
                Ok(_) => {}
                Err(why) => unmet.extend(why),
            }
            if from.elapsed() > bound {
                return Ok((None, unmet, check::Agreement::default()));
            }
            unmet.clear();
            std::thread::sleep(POLL);
        }
    }

    /// Robots that should be running now: everyone started so far.
    fn expected_running(&self) -> usize {
        self.incarnations.iter().filter(|&&c| c > 0).count()
    }

    fn run_plan(&mut self) -> Result<(StageResult, Vec<StageResult>)> {
        let plan = self.options.plan.clone();
        for &(i, share) in &plan.initial {
            self.write_map(i, share)?;
        }
        let before = self.counters();
        let t0 = Instant::now();
        for &(i, _) in &plan.initial {
            self.start(i)?;
        }
        let (after, unmet, agreement) = self.converge(t0, plan.baseline_within, &[])?;
        self.baseline = agreement.transforms.clone();
        let baseline = self.result(
            &Stage {
                fault: Fault::None,
                window: Duration::ZERO,
                grow: Vec::new(),
                converge_within: plan.baseline_within,
            },
            "baseline: fault-free start".to_owned(),
            after,
            unmet,
            &agreement,
            &before,
        );
        self.log(&format!("baseline: converged after {after:?} s"));
        let mut results = Vec::new();
        for stage in &plan.stages {
            let r = self.run_stage(stage)?;
            self.log(&format!(
                "{}: converged after {:?} s (bound {} s){}",
                r.fault,
                r.converged_after_s,
                r.bound_s,
                if r.unmet.is_empty() {
                    String::new()
                } else {
                    format!(": {:?}", r.unmet)
                }
            ));
            results.push(r);
        }
        let rest = plan.min_total.saturating_sub(self.started.elapsed());
        if !rest.is_zero() {
            self.log(&format!("soak for {:.0} s", rest.as_secs_f64()));
            let stage = Stage {
                fault: Fault::None,
                window: rest,
                grow: Vec::new(),
                converge_within: Duration::from_secs(60),
            };
            let r = self.run_stage(&stage)?;
            results.push(r);
        }
        Ok((baseline, results))
    }

    fn run_stage(&mut self, stage: &Stage) -> Result<StageResult> {
        let before = self.counters();
        let t0 = Instant::now();
        let emulated = self.apply(&stage.fault, true)?;
        let mut grew = Vec::new();
        for &(i, share) in &stage.grow {
            if self.shares.get(i).is_some_and(|&s| share > s) {
                self.write_map(i, share)?;
                grew.push(i);
            }
        }
        let (after, unmet, agreement) = match &stage.fault {
            Fault::Kill {
                robot,
                after,
                down_for,
            } => {
                self.sleep(*after)?;
                self.kill(*robot)?;
                self.sleep(*down_for)?;
                self.start(*robot)?;
                let healed = Instant::now();
                let r = self.converge(healed, stage.converge_within, &grew)?;
                let rest = stage.window.saturating_sub(t0.elapsed());
                self.sleep(rest)?;
                r
            }
            Fault::Join { robot } => {
                self.write_map(*robot, self.options.plan.join_share)?;
                self.start(*robot)?;
                let r = self.converge(t0, stage.converge_within, &grew)?;
                let rest = stage.window.saturating_sub(t0.elapsed());
                self.sleep(rest)?;
                r
            }
            fault if fault.measured_under_fault() => {
                let r = self.converge(t0, stage.converge_within, &grew)?;
                let rest = stage.window.saturating_sub(t0.elapsed());
                self.sleep(rest)?;
                self.apply(fault, false)?;
                r
            }
            fault => {
                self.sleep(stage.window)?;
                self.apply(fault, false)?;
                let healed = Instant::now();
                self.converge(healed, stage.converge_within, &grew)?
            }
        };
        Ok(self.result(stage, emulated, after, unmet, &agreement, &before))
    }

    /// Applies (`on`) or removes a fault; says how it was made.
    fn apply(&mut self, fault: &Fault, on: bool) -> Result<String> {
        if on {
            self.log(&format!("apply {}", fault.name()));
        } else {
            self.log(&format!("heal {}", fault.name()));
        }
        Ok(match fault {
            Fault::None => "nothing".to_owned(),
            Fault::Delay { ms } => {
                if on {
                    let before = self.connect_ms();
                    self.hold_packets(*ms, 0)?;
                    let during = self.connect_ms();
                    self.notes.borrow_mut().push(format!(
                        "TCP connect r0 -> r1 (one round trip): {before:.1} ms before, {during:.1} ms with the delay"
                    ));
                    self.round_trip.set(Some([before, during]));
                } else {
                    self.release_packets()?;
                }
                "iptables NFQUEUE on every robot's output; a user-space holder releases each packet after the delay"
                    .to_owned()
            }
            Fault::Heavy {
                loss_percent,
                dup_percent,
                jitter_ms,
            } => {
                let loss = Fault::Loss {
                    loss_percent: *loss_percent,
                    dup_percent: *dup_percent,
                };
                if on {
                    self.hold_packets(0, *jitter_ms)?;
                    self.apply(&loss, true)?;
                } else {
                    self.apply(&loss, false)?;
                    self.release_packets()?;
                }
                "nft numgen random drop + dup on every robot's output; NFQUEUE holds each packet a seeded random 0-20 ms, so packets overtake each other"
                    .to_owned()
            }
            Fault::Loss {
                loss_percent,
                dup_percent,
            } => {
                let sent = || self.counters().iter().map(|c| c.tx_packets).sum::<u64>();
                if on {
                    self.sent_at_loss = sent();
                    self.net.set_loss(*loss_percent, *dup_percent)?;
                } else {
                    let mut counts = super::netns::RuleCounts::default();
                    for i in 0..self.n() {
                        let c = self.net.rule_counts(i)?;
                        counts.dropped += c.dropped;
                        counts.duplicated += c.duplicated;
                    }
                    let total = sent().saturating_sub(self.sent_at_loss);
                    self.net.set_loss(0, 0)?;
                    // Dropped packets never reach the interface's counter; copies do.
                    let offered = total.saturating_sub(counts.duplicated) + counts.dropped;
                    self.notes.borrow_mut().push(format!(
                        "{} of {offered} packets dropped ({:.1} %), {} duplicated",
                        counts.dropped,
                        100.0 * counts.dropped as f64 / offered.max(1) as f64,
                        counts.duplicated
                    ));
                    self.loss_counts
                        .set(Some([offered, counts.dropped, counts.duplicated]));
                }
                if *dup_percent > 0 {
                    "nft numgen random drop + dup on every robot's output hook".to_owned()
                } else {
                    "nft numgen random drop on every robot's output hook".to_owned()
                }
            }
            Fault::Rate { kbit } => {
                self.net.set_rate(on.then_some(*kbit))?;
                "tbf on both ends of every veth (burst 32 kbit, latency 400 ms)".to_owned()
            }
            Fault::Cut { robot } => {
                self.net.set_link(*robot, !on)?;
                "the bridge's end of the robot's veth set down".to_owned()
            }
            Fault::Partition { a, b } => {
                if on {
                    self.net.partition(a, b)?;
                } else {
                    self.net.partition(&[], &[])?;
                }
                "nft drops between the halves' addresses, both ways".to_owned()
            }
            Fault::Kill { .. } => "SIGKILL of the agent, restarted by the harness".to_owned(),
            Fault::Join { .. } => "the agent started late".to_owned(),
        })
    }

    /// Every robot's outgoing packets held `ms` plus up to `jitter_ms` by a delayer in its
    /// namespace.
    fn hold_packets(&mut self, ms: u32, jitter_ms: u32) -> Result<()> {
        for i in 0..self.n() {
            let seed = self.options.seed.wrapping_add(i as u64);
            let p =
                agents::spawn_delay(&self.options.paths, self.net.ns(i), i, ms, jitter_ms, seed)?;
            self.delays.push(p);
        }
        // The queue must be bound before packets go to it, or they are dropped.
        std::thread::sleep(Duration::from_millis(500));
        self.net.set_delay(true)
    }

    fn release_packets(&mut self) -> Result<()> {
        self.net.set_delay(false)?;
        for mut p in self.delays.drain(..) {
            p.kill()?;
        }
        Ok(())
    }

    /// How long a TCP connect from robot 0 to robot 1's Zenoh port takes (one round trip),
    /// milliseconds; NaN if it could not be measured.
    fn connect_ms(&self) -> f64 {
        let out = std::process::Command::new("ip")
            .args(["netns", "exec", self.net.ns(0)])
            .arg(&self.options.paths.harness_bin)
            .args(["probe", "--connect"])
            .arg(format!("{}:{}", super::netns::addr(1), agents::ZENOH_PORT))
            .output();
        match out {
            Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout)
                .trim()
                .parse()
                .unwrap_or(f64::NAN),
            Ok(o) => {
                self.notes.borrow_mut().push(format!(
                    "probe failed: {}",
                    String::from_utf8_lossy(&o.stderr).trim()
                ));
                f64::NAN
            }
            Err(e) => {
                self.notes.borrow_mut().push(format!("probe failed: {e}"));
                f64::NAN
            }
        }
    }

    fn result(
        &self,
        stage: &Stage,
        emulated: String,
        after: Option<f64>,
        unmet: Vec<String>,
        agreement: &check::Agreement,
        before: &[Counters],
    ) -> StageResult {
        let now = self.counters();
        let bytes = now
            .iter()
            .zip(before)
            .map(|(a, b)| Counters {
                tx_bytes: a.tx_bytes.saturating_sub(b.tx_bytes),
                rx_bytes: a.rx_bytes.saturating_sub(b.rx_bytes),
                tx_packets: a.tx_packets.saturating_sub(b.tx_packets),
            })
            .collect();
        let moved = agreement
            .transforms
            .iter()
            .filter_map(|(k, t)| {
                let b = self.baseline.get(k)?;
                Some(((t[0] - b[0]).powi(2) + (t[1] - b[1]).powi(2)).sqrt())
            })
            .fold(0.0, f64::max);
        let peak_rss_kb = (0..self.n())
            .map(|i| {
                self.agents
                    .get(i)
                    .and_then(Option::as_ref)
                    .and_then(|p| agents::memory_kb(p.pid()))
                    .map(|(_, hwm)| hwm)
            })
            .collect();
        StageResult {
            fault: stage.fault.name(),
            emulated,
            window_s: stage.window.as_secs_f64(),
            converged_after_s: after,
            bound_s: stage.converge_within.as_secs_f64(),
            unmet,
            worst_m: agreement.worst_m,
            worst_deg: agreement.worst_deg,
            moved_from_baseline_m: moved,
            bytes,
            peak_rss_kb,
            notes: std::mem::take(&mut *self.notes.borrow_mut()),
            round_trip_ms: self.round_trip.take(),
            packets_sent_dropped_duplicated: self.loss_counts.take(),
        }
    }

    /// SIGTERM to every agent (outputs flushed), its exit checked, its merged map compared
    /// with the reference merge at the truth.
    fn stop_and_check(&mut self) -> Vec<(usize, usize)> {
        let mut cells = Vec::new();
        for i in 0..self.n() {
            let Some(mut p) = self.agents.get_mut(i).and_then(Option::take) else {
                continue;
            };
            match p.terminate(Duration::from_secs(20)) {
                Ok(exit) if exit.success() => {}
                Ok(exit) => self
                    .failures
                    .push(format!("r{i} exited with {exit} on SIGTERM")),
                Err(e) => self.failures.push(format!("r{i}: {e:#}")),
            }
            let merged = load_map(
                &self.options.paths.out_dir(i).join("merged.yaml"),
                &LoadOptions::default(),
            );
            let reference = check::reference_known_cells(&self.truth, i);
            match (merged, reference) {
                (Ok(m), Ok(r)) => {
                    let known = m.grid.known_cells();
                    cells.push((known, r));
                    let off = (known as f64 - r as f64).abs() / r.max(1) as f64;
                    if self.shares.iter().all(|&s| s >= 1.0) && off > MERGED_CELLS_TOLERANCE {
                        self.failures.push(format!(
                            "r{i}'s merged map knows {known} cells, the reference merge {r}"
                        ));
                    }
                }
                (Err(e), _) => self.failures.push(format!("r{i}: merged map: {e:#}")),
                (_, Err(e)) => self.failures.push(format!("reference merge: {e:#}")),
            }
        }
        for p in self.forwards.iter_mut().chain(self.delays.iter_mut()) {
            // Nothing to flush in them.
            p.kill().ok();
        }
        cells
    }
}

/// `grid` with only the left `share` of its columns known.
pub fn partial(grid: &OccupancyGrid, share: f64) -> OccupancyGrid {
    let mut g = grid.clone();
    if share >= 1.0 {
        return g;
    }
    let cut = (f64::from(g.width()) * share.max(0.0)) as u32;
    for row in 0..g.height() {
        for col in cut..g.width() {
            g.set(col, row, UNKNOWN);
        }
    }
    g
}

/// The report as Markdown: a table of stages, then memory and anything that went wrong.
pub fn markdown(report: &Report) -> String {
    let mut s = String::new();
    s.push_str(
        "| fault | emulated how | window | converged after (bound) | worst error | moved from baseline | bytes per agent, tx/rx (kB) | peak RSS (MB) |\n|---|---|---|---|---|---|---|---|\n",
    );
    for r in std::iter::once(&report.baseline).chain(&report.stages) {
        let conv = r
            .converged_after_s
            .map_or_else(|| "**no**".to_owned(), |t| format!("{t:.1} s"));
        let bytes = r
            .bytes
            .iter()
            .enumerate()
            .map(|(i, c)| format!("r{i} {}/{}", c.tx_bytes / 1000, c.rx_bytes / 1000))
            .collect::<Vec<_>>()
            .join(", ");
        let rss = r
            .peak_rss_kb
            .iter()
            .map(|k| k.map_or_else(|| "-".to_owned(), |k| format!("{:.0}", k as f64 / 1024.0)))
            .collect::<Vec<_>>()
            .join(" / ");
        s.push_str(&format!(
            "| {} | {} | {:.0} s | {} ({:.0} s) | {:.3} m, {:.2}° | {:.3} m | {} | {} |\n",
            r.fault,
            r.emulated,
            r.window_s,
            conv,
            r.bound_s,
            r.worst_m,
            r.worst_deg,
            r.moved_from_baseline_m,
            bytes,
            rss
        ));
    }
    for r in std::iter::once(&report.baseline).chain(&report.stages) {
        for n in &r.notes {
            s.push_str(&format!("\n{}: {n}\n", r.fault));
        }
    }
    s.push_str(&format!("\nTotal {:.0} s.\n", report.total_s));
    let mut by_agent: BTreeMap<(usize, usize), Vec<&MemorySample>> = BTreeMap::new();
    for m in &report.memory {
        by_agent
            .entry((m.robot, m.incarnation))
            .or_default()
            .push(m);
    }
    s.push_str("\n| agent (start) | lived | RSS at 2 min | RSS at the end | peak (VmHWM) |\n|---|---|---|---|---|\n");
    for ((robot, inc), samples) in &by_agent {
        let at = |age: f64| {
            samples.iter().find(|m| m.age_s >= age).map_or_else(
                || "-".to_owned(),
                |m| format!("{:.1} MB", m.rss_kb as f64 / 1024.0),
            )
        };
        let last = samples.last();
        s.push_str(&format!(
            "| r{robot} ({}) | {:.0} s | {} | {} | {} |\n",
            inc + 1,
            last.map_or(0.0, |m| m.age_s),
            at(120.0),
            last.map_or_else(
                || "-".to_owned(),
                |m| format!("{:.1} MB", m.rss_kb as f64 / 1024.0)
            ),
            last.map_or_else(
                || "-".to_owned(),
                |m| format!("{:.1} MB", m.hwm_kb as f64 / 1024.0)
            ),
        ));
    }
    s.push_str("\nFinal merged maps, known cells (agent / reference merge at the truth): ");
    s.push_str(
        &report
            .merged_cells
            .iter()
            .enumerate()
            .map(|(i, (a, r))| format!("r{i} {a} / {r}"))
            .collect::<Vec<_>>()
            .join(", "),
    );
    s.push('\n');
    if !report.refused_starts.is_empty() {
        s.push_str("\nRefused starts (restarted after 5 s, as systemd's RestartSec):\n");
        for r in &report.refused_starts {
            s.push_str(&format!("- {r}\n"));
        }
    }
    if !report.failures.is_empty() {
        s.push_str("\nFailures:\n");
        for f in &report.failures {
            s.push_str(&format!("- {f}\n"));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partial_map_knows_only_its_left_share() {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/cases/trio_freiburg");
        let truth = Truth::load(&dir, &check::TRIO_ORDER).unwrap();
        let full = truth.map(0).unwrap();
        let half = partial(full, 0.5);
        assert!(half.known_cells() < full.known_cells());
        assert!(half.known_cells() > 0);
        assert_eq!(partial(full, 1.0).cells(), full.cells());
        let cut = full.width() / 2;
        for row in 0..full.height() {
            assert_eq!(half.get(cut, row), Some(UNKNOWN));
        }
    }
}
