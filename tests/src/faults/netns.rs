//! Network namespaces for a swarm: one per robot, each with a veth pair whose other end is on
//! a bridge in a hub namespace of its own, so nothing touches the host's interfaces.
//! Addresses are `10.77.0.(10+i)/24` and exist only inside these namespaces. Removed on drop.
//!
//! Faults, without `netem` (this kernel has none):
//! - loss and duplication: nftables `numgen random` rules on each robot's output hook;
//! - rate: a `tbf` qdisc on both ends of each veth (each direction);
//! - a cut link: the bridge's end of the robot's veth set down;
//! - a partition: nftables drops between the halves' addresses, both ways, in every robot;
//! - delay: an iptables `NFQUEUE` rule hands each outgoing packet to [`super::delay`], which
//!   holds it (this kernel has the xtables NFQUEUE target but not nftables' `queue`).

use anyhow::{Context, Result, bail};
use std::net::Ipv4Addr;
use std::process::{Command, Stdio};

/// The hub's bridge.
const BRIDGE: &str = "br0";
/// The robot's end of its veth, inside its namespace.
const ROBOT_IF: &str = "eth0";
/// The nftables table the faults live in, in each robot's namespace.
const TABLE: &str = "swarmfault";

/// The address of robot `i`.
pub fn addr(i: usize) -> Ipv4Addr {
    Ipv4Addr::new(10, 77, 0, 10 + u8::try_from(i).unwrap_or(u8::MAX - 10))
}

/// The packet filters of one robot's namespace.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Filters {
    /// Packets to other robots dropped, percent.
    pub loss_percent: u8,
    /// Packets to other robots sent twice, percent.
    pub dup_percent: u8,
    /// Addresses this robot can neither reach nor hear.
    pub blocked: Vec<Ipv4Addr>,
}

/// The nftables script that replaces the fault table with `filters` (an empty table when
/// there is nothing to do). The `table` line before `delete` makes the delete safe when the
/// table is not there yet.
pub fn nft_script(filters: &Filters) -> String {
    let mut out = Vec::new();
    let mut inp = Vec::new();
    if !filters.blocked.is_empty() {
        let set = filters
            .blocked
            .iter()
            .map(Ipv4Addr::to_string)
            .collect::<Vec<_>>()
            .join(", ");
        out.push(format!("ip daddr {{ {set} }} drop"));
        inp.push(format!("ip saddr {{ {set} }} drop"));
    }
    // Duplicate before dropping: a duplicated packet may then lose one copy or both.
    if filters.dup_percent > 0 {
        out.push(format!(
            "ip daddr 10.77.0.0/24 numgen random mod 100 < {} counter dup to ip daddr device {ROBOT_IF}",
            filters.dup_percent
        ));
    }
    if filters.loss_percent > 0 {
        out.push(format!(
            "ip daddr 10.77.0.0/24 numgen random mod 100 < {} counter drop",
            filters.loss_percent
        ));
    }
    let chain = |name: &str, hook: &str, rules: &[String]| {
        let mut c =
            format!("  chain {name} {{\n    type filter hook {hook} priority 0; policy accept;\n");
        for r in rules {
            c.push_str("    ");
            c.push_str(r);
            c.push('\n');
        }
        c.push_str("  }\n");
        c
    };
    format!(
        "table ip {TABLE} {{}}\ndelete table ip {TABLE}\ntable ip {TABLE} {{\n{}{}}}\n",
        chain("out", "output", &out),
        chain("in", "input", &inp)
    )
}

/// Why this machine cannot run the namespaced tests, if it cannot.
pub fn missing_rights() -> Option<String> {
    let uid = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("Uid:"))
                .and_then(|l| l.split_whitespace().nth(1).map(str::to_owned))
        });
    if uid.as_deref() != Some("0") {
        return Some(format!(
            "not root (effective uid {}): creating network namespaces needs CAP_NET_ADMIN",
            uid.as_deref().unwrap_or("unknown")
        ));
    }
    for tool in ["ip", "tc", "nft", "iptables"] {
        let found = Command::new(tool)
            .arg("-V")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok();
        if !found {
            return Some(format!(
                "`{tool}` not found (scripts/setup.sh installs iproute2, nftables and iptables)"
            ));
        }
    }
    let probe = format!("swfprobe{}", std::process::id());
    match run("ip", &["netns", "add", &probe]) {
        Ok(()) => {
            if let Err(e) = run("ip", &["netns", "del", &probe]) {
                return Some(format!("cannot remove a probe namespace: {e:#}"));
            }
            None
        }
        Err(e) => Some(format!("cannot create a network namespace: {e:#}")),
    }
}

/// Runs a command; fails with its stderr.
fn run(program: &str, args: &[&str]) -> Result<()> {
    let out = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("running {program}"))?;
    if !out.status.success() {
        bail!(
            "`{program} {}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

fn run_stdin(program: &str, args: &[&str], input: &str) -> Result<()> {
    use std::io::Write;
    let mut child = Command::new(program)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("running {program}"))?;
    child
        .stdin
        .take()
        .context("no stdin")?
        .write_all(input.as_bytes())?;
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!(
            "`{program} {}` failed: {}\n{input}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

/// Bytes and packets through one robot's interface.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Counters {
    /// Bytes sent by the robot.
    pub tx_bytes: u64,
    /// Bytes received by the robot.
    pub rx_bytes: u64,
    /// Packets sent.
    pub tx_packets: u64,
}

/// What the random rules of one robot did so far: packets dropped, packets duplicated.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RuleCounts {
    /// Dropped by the loss rule.
    pub dropped: u64,
    /// Copied by the duplication rule.
    pub duplicated: u64,
}

/// The counters of the random rules in `nft list table` output.
pub fn parse_rule_counts(listing: &str) -> RuleCounts {
    let mut counts = RuleCounts::default();
    for line in listing.lines().filter(|l| l.contains("numgen")) {
        let packets = line
            .split_whitespace()
            .skip_while(|w| *w != "packets")
            .nth(1)
            .and_then(|n| n.parse::<u64>().ok())
            .unwrap_or(0);
        if line.contains(" dup ") {
            counts.duplicated += packets;
        } else if line.trim_end().ends_with("drop") {
            counts.dropped += packets;
        }
    }
    counts
}

/// The namespaces of one swarm; removed on drop.
#[derive(Debug)]
pub struct Network {
    hub: String,
    robots: Vec<String>,
    filters: Vec<Filters>,
}

impl Network {
    /// Creates the hub and `n` robot namespaces named after `prefix` (unique per run: put
    /// the process id in it).
    pub fn create(prefix: &str, n: usize) -> Result<Self> {
        let mut net = Self {
            hub: format!("{prefix}-hub"),
            robots: Vec::new(),
            filters: vec![Filters::default(); n],
        };
        // Whatever fails from here on, drop removes what was made.
        run("ip", &["netns", "add", &net.hub])?;
        let hub = net.hub.clone();
        run("ip", &["-n", &hub, "link", "set", "lo", "up"])?;
        run("ip", &["-n", &hub, "link", "add", BRIDGE, "type", "bridge"])?;
        run("ip", &["-n", &hub, "link", "set", BRIDGE, "up"])?;
        for i in 0..n {
            let ns = format!("{prefix}-r{i}");
            run("ip", &["netns", "add", &ns])?;
            net.robots.push(ns.clone());
            let hub_if = hub_if(i);
            run(
                "ip",
                &[
                    "-n", &hub, "link", "add", &hub_if, "type", "veth", "peer", "name", ROBOT_IF,
                    "netns", &ns,
                ],
            )?;
            run(
                "ip",
                &["-n", &hub, "link", "set", &hub_if, "master", BRIDGE, "up"],
            )?;
            let cidr = format!("{}/24", addr(i));
            run("ip", &["-n", &ns, "addr", "add", &cidr, "dev", ROBOT_IF])?;
            run("ip", &["-n", &ns, "link", "set", ROBOT_IF, "up"])?;
            run("ip", &["-n", &ns, "link", "set", "lo", "up"])?;
            net.apply(i)?;
        }
        Ok(net)
    }

    /// Robot `i`'s namespace.
    pub fn ns(&self, i: usize) -> &str {
        self.robots.get(i).map_or("", String::as_str)
    }

    /// How many robots.
    pub fn len(&self) -> usize {
        self.robots.len()
    }

    /// No robots.
    pub fn is_empty(&self) -> bool {
        self.robots.is_empty()
    }

    fn apply(&self, i: usize) -> Result<()> {
        let filters = self.filters.get(i).cloned().unwrap_or_default();
        run_stdin(
            "ip",
            &["netns", "exec", self.ns(i), "nft", "-f", "-"],
            &nft_script(&filters),
        )
    }

    /// Every robot drops `loss_percent` and duplicates `dup_percent` of the packets it sends
    /// to the others (0 and 0: none).
    pub fn set_loss(&mut self, loss_percent: u8, dup_percent: u8) -> Result<()> {
        for i in 0..self.len() {
            if let Some(f) = self.filters.get_mut(i) {
                f.loss_percent = loss_percent;
                f.dup_percent = dup_percent;
            }
            self.apply(i)?;
        }
        Ok(())
    }

    /// Every robot's packets to the others go through netfilter queue
    /// [`super::delay::QUEUE`] (or not); someone must hold the queue, or they are dropped.
    pub fn set_delay(&self, on: bool) -> Result<()> {
        let queue = super::delay::QUEUE.to_string();
        for i in 0..self.len() {
            let op = if on { "-A" } else { "-D" };
            run(
                "ip",
                &[
                    "netns",
                    "exec",
                    self.ns(i),
                    "iptables",
                    op,
                    "OUTPUT",
                    "-d",
                    "10.77.0.0/24",
                    "-j",
                    "NFQUEUE",
                    "--queue-num",
                    &queue,
                ],
            )?;
        }
        Ok(())
    }

    /// The halves `a` and `b` cannot reach each other (empty halves: healed).
    pub fn partition(&mut self, a: &[usize], b: &[usize]) -> Result<()> {
        for i in 0..self.len() {
            let blocked = if a.contains(&i) {
                b.iter().map(|&j| addr(j)).collect()
            } else if b.contains(&i) {
                a.iter().map(|&j| addr(j)).collect()
            } else {
                Vec::new()
            };
            if let Some(f) = self.filters.get_mut(i) {
                f.blocked = blocked;
            }
            self.apply(i)?;
        }
        Ok(())
    }

    /// Limits every link to `kbit` each way (`None`: no limit).
    pub fn set_rate(&self, kbit: Option<u32>) -> Result<()> {
        for i in 0..self.len() {
            let hub_if = hub_if(i);
            for (ns, dev) in [(self.ns(i), ROBOT_IF), (self.hub.as_str(), hub_if.as_str())] {
                match kbit {
                    // A burst of 4 KB (a few frames) and a queue of at most 400 ms: a weak
                    // Wi-Fi link, not a deep buffer.
                    Some(kbit) => run(
                        "ip",
                        &[
                            "netns",
                            "exec",
                            ns,
                            "tc",
                            "qdisc",
                            "replace",
                            "dev",
                            dev,
                            "root",
                            "tbf",
                            "rate",
                            &format!("{kbit}kbit"),
                            "burst",
                            "32kbit",
                            "latency",
                            "400ms",
                        ],
                    )?,
                    None => run(
                        "ip",
                        &[
                            "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root",
                        ],
                    )?,
                }
            }
        }
        Ok(())
    }

    /// Cuts (`up == false`) or restores robot `i`'s link at the bridge.
    pub fn set_link(&self, i: usize, up: bool) -> Result<()> {
        let state = if up { "up" } else { "down" };
        run("ip", &["-n", &self.hub, "link", "set", &hub_if(i), state])
    }

    /// What robot `i`'s random rules did since they were last set.
    pub fn rule_counts(&self, i: usize) -> Result<RuleCounts> {
        let out = Command::new("ip")
            .args([
                "netns",
                "exec",
                self.ns(i),
                "nft",
                "list",
                "table",
                "ip",
                TABLE,
            ])
            .output()
            .context("running nft")?;
        if !out.status.success() {
            bail!("nft list: {}", String::from_utf8_lossy(&out.stderr).trim());
        }
        Ok(parse_rule_counts(&String::from_utf8_lossy(&out.stdout)))
    }

    /// Bytes through robot `i`'s interface so far.
    pub fn counters(&self, i: usize) -> Result<Counters> {
        let out = Command::new("ip")
            .args([
                "-n",
                self.ns(i),
                "-j",
                "-s",
                "link",
                "show",
                "dev",
                ROBOT_IF,
            ])
            .output()
            .context("running ip")?;
        if !out.status.success() {
            bail!(
                "ip -s link: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        parse_counters(&out.stdout)
    }
}

/// The bridge's end of robot `i`'s veth.
fn hub_if(i: usize) -> String {
    format!("v{i}")
}

/// `ip -j -s link show dev X`'s byte counters.
pub fn parse_counters(json: &[u8]) -> Result<Counters> {
    let v: serde_json::Value = serde_json::from_slice(json).context("ip -j output")?;
    let stats = v
        .get(0)
        .and_then(|l| l.get("stats64"))
        .context("no stats64 in ip's output")?;
    let bytes = |dir: &str| {
        stats
            .get(dir)
            .and_then(|d| d.get("bytes"))
            .and_then(serde_json::Value::as_u64)
            .with_context(|| format!("no {dir} bytes in ip's output"))
    };
    let tx_packets = stats
        .get("tx")
        .and_then(|d| d.get("packets"))
        .and_then(serde_json::Value::as_u64)
        .context("no tx packets in ip's output")?;
    Ok(Counters {
        tx_bytes: bytes("tx")?,
        rx_bytes: bytes("rx")?,
        tx_packets,
    })
}

impl Drop for Network {
    fn drop(&mut self) {
        // Removing a namespace removes its interfaces (a veth's peer with it) and rules.
        for ns in self.robots.iter().chain(std::iter::once(&self.hub)) {
            if let Err(e) = run("ip", &["netns", "del", ns]) {
                eprintln!("faults: cleaning up: {e:#}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_faults_is_an_empty_table_that_replaces_the_old_one() {
        let s = nft_script(&Filters::default());
        assert!(s.starts_with("table ip swarmfault {}\ndelete table ip swarmfault\n"));
        assert!(!s.contains("drop") && !s.contains("dup") && !s.contains("queue"));
    }

    #[test]
    fn loss_duplication_and_a_partition_become_rules() {
        let s = nft_script(&Filters {
            loss_percent: 10,
            dup_percent: 30,
            blocked: vec![addr(1), addr(2)],
        });
        assert!(
            s.contains("ip daddr { 10.77.0.11, 10.77.0.12 } drop"),
            "{s}"
        );
        assert!(
            s.contains("ip saddr { 10.77.0.11, 10.77.0.12 } drop"),
            "{s}"
        );
        assert!(s.contains("numgen random mod 100 < 10 counter drop"), "{s}");
        assert!(
            s.contains("numgen random mod 100 < 30 counter dup to ip daddr device eth0"),
            "{s}"
        );
        // Duplication comes before loss in the output chain.
        assert!(s.find("dup to").unwrap() < s.find("< 10 counter drop").unwrap());
    }

    #[test]
    fn rule_counters_are_read_from_nft_listing() {
        let listing = "table ip swarmfault {\n\tchain out {\n\t\ttype filter hook output priority filter; policy accept;\n\t\tip daddr 10.77.0.0/24 numgen random mod 100 < 30 counter packets 7 bytes 900 dup to ip daddr device \"eth0\"\n\t\tip daddr 10.77.0.0/24 numgen random mod 100 < 30 counter packets 12 bytes 1400 drop\n\t}\n}\n";
        assert_eq!(
            parse_rule_counts(listing),
            RuleCounts {
                dropped: 12,
                duplicated: 7
            }
        );
    }

    #[test]
    fn counters_are_read_from_ip_json() {
        let json = br#"[{"ifname":"eth0","stats64":{"rx":{"bytes":290,"packets":3},"tx":{"bytes":180,"packets":2}}}]"#;
        assert_eq!(
            parse_counters(json).unwrap(),
            Counters {
                tx_bytes: 180,
                rx_bytes: 290,
                tx_packets: 2
            }
        );
        assert!(parse_counters(b"[]").is_err());
    }
}
