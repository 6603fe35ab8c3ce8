//! The processes of a run, each in its robot's namespace (`ip netns exec`, which execs: the
//! child's pid is the program's), their stderr in files: `swarm-agent run`, the forward of its
//! HTTP view to a Unix socket, and the packet delayer while a delay is on. The agent's memory
//! from `/proc/<pid>/status`.

use super::netns;
use agent::status::StatusJson;
use anyhow::{Context, Result, bail};
use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The agent's Zenoh listener, on the robot's address.
pub const ZENOH_PORT: u16 = 7447;
/// The agent's HTTP view, on its namespace's loopback.
pub const HTTP_PORT: u16 = 8080;

/// Where things are.
#[derive(Debug, Clone)]
pub struct Paths {
    /// `swarm-agent`.
    pub agent_bin: PathBuf,
    /// `swarm-faults` (for its `forward` and `delay`).
    pub harness_bin: PathBuf,
    /// The run's folder: one folder per robot below it.
    pub run_dir: PathBuf,
}

impl Paths {
    /// Robot `i`'s folder.
    pub fn robot_dir(&self, i: usize) -> PathBuf {
        self.run_dir.join(format!("r{i}"))
    }
    /// Robot `i`'s map (written by the harness, read by the agent).
    pub fn map_file(&self, i: usize) -> PathBuf {
        self.robot_dir(i).join("map.yaml")
    }
    /// The Unix socket to robot `i`'s HTTP view.
    pub fn http_socket(&self, i: usize) -> PathBuf {
        self.robot_dir(i).join("http.sock")
    }
    /// Robot `i`'s output folder.
    pub fn out_dir(&self, i: usize) -> PathBuf {
        self.robot_dir(i).join("out")
    }
}

/// A child process, killed (SIGKILL) on drop if still running.
#[derive(Debug)]
pub struct Proc {
    child: Child,
    /// When it started.
    pub started: Instant,
    /// Its stderr.
    pub stderr: PathBuf,
}

impl Proc {
    /// Its pid.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Whether it has exited (and how).
    pub fn exited(&mut self) -> Result<Option<std::process::ExitStatus>> {
        Ok(self.child.try_wait()?)
    }

    /// SIGKILL, and reap it.
    pub fn kill(&mut self) -> Result<()> {
        self.child.kill().context("SIGKILL")?;
        self.child.wait().context("reaping")?;
        Ok(())
    }

    /// SIGTERM, then wait up to `grace` for a clean exit (SIGKILL after that).
    pub fn terminate(&mut self, grace: Duration) -> Result<std::process::ExitStatus> {
        let status = Command::new("kill")
            .args(["-TERM", &self.pid().to_string()])
            .status()
            .context("running kill")?;
        if !status.success() {
            bail!("kill -TERM {} failed", self.pid());
        }
        let deadline = Instant::now() + grace;
        loop {
            if let Some(exit) = self.child.try_wait()? {
                return Ok(exit);
            }
            if Instant::now() > deadline {
                self.kill()?;
                bail!(
                    "pid {} did not stop within {grace:?} of SIGTERM",
                    self.pid()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            // A process left behind keeps its namespace alive; nothing else to do if it fails.
            self.child.kill().ok();
            self.child.wait().ok();
        }
    }
}

fn spawn_in(ns: &str, program: &Path, args: &[String], stderr: &Path) -> Result<Proc> {
    let err =
        std::fs::File::create(stderr).with_context(|| format!("creating {}", stderr.display()))?;
    let child = Command::new("ip")
        .args(["netns", "exec", ns])
        .arg(program)
        .args(args)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(err)
        .spawn()
        .with_context(|| format!("starting {} in {ns}", program.display()))?;
    Ok(Proc {
        child,
        started: Instant::now(),
        stderr: stderr.to_owned(),
    })
}

/// Starts the forward of robot `i`'s HTTP view to its Unix socket, in namespace `ns`.
pub fn spawn_forward(paths: &Paths, ns: &str, i: usize) -> Result<Proc> {
    let args = vec![
        "forward".to_owned(),
        "--unix".to_owned(),
        paths.http_socket(i).display().to_string(),
        "--to".to_owned(),
        format!("127.0.0.1:{HTTP_PORT}"),
    ];
    spawn_in(
        ns,
        &paths.harness_bin,
        &args,
        &paths.robot_dir(i).join("forward.stderr"),
    )
}

/// Starts robot `i`'s packet delayer in namespace `ns`: `ms` plus up to `jitter_ms`, drawn
/// from `seed`.
pub fn spawn_delay(
    paths: &Paths,
    ns: &str,
    i: usize,
    ms: u32,
    jitter_ms: u32,
    seed: u64,
) -> Result<Proc> {
    let args = vec![
        "delay".to_owned(),
        "--ms".to_owned(),
        ms.to_string(),
        "--jitter-ms".to_owned(),
        jitter_ms.to_string(),
        "--seed".to_owned(),
        seed.to_string(),
    ];
    spawn_in(
        ns,
        &paths.harness_bin,
        &args,
        &paths.robot_dir(i).join("delay.stderr"),
    )
}

/// Starts robot `i`'s agent (its `incarnation`-th start) in `ns`, connecting to the robots in
/// `connect_to`.
pub fn spawn_agent(
    paths: &Paths,
    ns: &str,
    swarm: &str,
    i: usize,
    connect_to: &[usize],
    incarnation: usize,
) -> Result<Proc> {
    let mut args: Vec<String> = [
        "run",
        "--robot-id",
        &super::check::robot_id(i),
        "--swarm",
        swarm,
        "--no-multicast",
        "--listen",
        &format!("tcp/{}:{ZENOH_PORT}", netns::addr(i)),
        "--http",
        &format!("127.0.0.1:{HTTP_PORT}"),
        "--output-interval-ms",
        "1000",
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect();
    args.push("--map".to_owned());
    args.push(paths.map_file(i).display().to_string());
    args.push("--output".to_owned());
    args.push(paths.out_dir(i).display().to_string());
    for &j in connect_to {
        args.push("--connect".to_owned());
        args.push(format!("tcp/{}:{ZENOH_PORT}", netns::addr(j)));
    }
    spawn_in(
        ns,
        &paths.agent_bin,
        &args,
        &paths
            .robot_dir(i)
            .join(format!("agent.{incarnation}.stderr")),
    )
}

/// GET `path` over the Unix socket `socket` (HTTP/1.0, so the answer ends with the stream).
pub fn http_get(socket: &Path, path: &str) -> Result<Vec<u8>> {
    let mut s = UnixStream::connect(socket)
        .with_context(|| format!("connecting to {}", socket.display()))?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    s.set_write_timeout(Some(Duration::from_secs(5)))?;
    // One write: `write!` on the bare stream sends the request in pieces, and a server that
    // answers after its first read and closes leaves the rest to a broken pipe.
    let request = format!("GET {path} HTTP/1.0\r\nHost: agent\r\nConnection: close\r\n\r\n");
    s.write_all(request.as_bytes())?;
    let mut reply = Vec::new();
    s.take(64 * 1024 * 1024).read_to_end(&mut reply)?;
    let split = reply
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .context("no end of headers")?;
    let head = String::from_utf8_lossy(reply.get(..split).unwrap_or_default()).into_owned();
    if !head.starts_with("HTTP/1.0 200") && !head.starts_with("HTTP/1.1 200") {
        bail!("GET {path}: {}", head.lines().next().unwrap_or_default());
    }
    Ok(reply.get(split + 4..).unwrap_or_default().to_vec())
}

/// Robot `i`'s live status.
pub fn status(paths: &Paths, i: usize) -> Result<StatusJson> {
    let body = http_get(&paths.http_socket(i), "/status.json")?;
    serde_json::from_slice(&body).context("status.json")
}

/// Resident memory of `pid` now and at its peak, kilobytes (`VmRSS`, `VmHWM`).
pub fn memory_kb(pid: u32) -> Option<(u64, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse::<u64>().ok())
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

/// Lines of `stderr` that show a panic or an error exit.
pub fn panics(stderr: &Path) -> Vec<String> {
    std::fs::read_to_string(stderr)
        .unwrap_or_default()
        .lines()
        .filter(|l| l.contains("panicked at") || l.contains("RUST_BACKTRACE"))
        .map(str::to_owned)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_of_this_process_is_read() {
        let (rss, hwm) = memory_kb(std::process::id()).unwrap();
        assert!(rss > 0 && hwm >= rss);
    }

    #[test]
    fn a_panic_in_stderr_is_found() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e");
        std::fs::write(
            &path,
            "INFO starting\nthread 'x' panicked at src/a.rs:1:2:\nboom\n",
        )
        .unwrap();
        assert_eq!(panics(&path).len(), 1);
        std::fs::write(&path, "INFO starting\n").unwrap();
        assert!(panics(&path).is_empty());
    }

    #[test]
    fn http_over_a_unix_socket_reads_the_body() {
        let dir = tempfile::tempdir().unwrap();
        let sock = dir.path().join("s");
        let listener = std::os::unix::net::UnixListener::bind(&sock).unwrap();
        std::thread::spawn(move || {
            let (mut c, _) = listener.accept().unwrap();
            // The whole request, up to the blank line that ends its headers.
            let mut request = Vec::new();
            let mut buf = [0u8; 1024];
            while !request.windows(4).any(|w| w == b"\r\n\r\n") {
                let n = c.read(&mut buf).unwrap();
                assert!(n > 0, "the request ended before its headers did");
                request.extend_from_slice(&buf[..n]);
            }
            assert!(request.starts_with(b"GET /status.json HTTP/1.0\r\n"));
            c.write_all(b"HTTP/1.0 200 OK\r\ncontent-length: 2\r\n\r\n{}")
                .unwrap();
        });
        assert_eq!(http_get(&sock, "/status.json").unwrap(), b"{}");
    }
}
