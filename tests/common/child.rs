//! The real `vgloc serve` binary as a child process, for tests whose request might kill
//! the server (an abort must fail the test, not end the test run) or that read its memory.

use super::server::wait_ready;
use std::io::BufRead;
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};

/// `vgloc serve --bind 127.0.0.1:0` with `env`, its log (stderr) to `log`; the caller adds
/// the rest of the arguments and stdout.
pub fn serve_command(env: &[(&str, &str)], log: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vgloc"));
    cmd.args(["serve", "--bind", "127.0.0.1:0"])
        .stderr(std::fs::File::create(log).unwrap())
        .envs(env.iter().copied());
    cmd
}

/// A running `vgloc serve`; killed when dropped.
pub struct ChildServer {
    /// The server process.
    pub child: Child,
    /// Where it listens.
    pub addr: SocketAddr,
}

impl ChildServer {
    /// Starts `vgloc serve --bind 127.0.0.1:0 --db DB` with `env`, logs to `log`; returns
    /// once `/readyz` answers 200.
    pub fn start(db: &Path, env: &[(&str, &str)], log: &Path) -> ChildServer {
        let mut cmd = serve_command(env, log);
        cmd.arg("--db").arg(db).stdout(Stdio::piped());
        let mut child = cmd.spawn().unwrap();
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = match line.trim().strip_prefix("listening on http://") {
            Some(a) => a.parse().unwrap(),
            None => {
                let _ = child.kill();
                panic!(
                    "unexpected first line {line:?}; log:\n{}",
                    std::fs::read_to_string(log).unwrap_or_default()
                )
            }
        };
        wait_ready(addr);
        ChildServer { child, addr }
    }

    /// Whether the process is still running.
    pub fn running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Peak resident memory of the process so far (`VmHWM`), in bytes.
    pub fn peak_rss(&self) -> u64 {
        proc_status_kb(self.child.id(), "VmHWM:") * 1024
    }

    /// Resident memory now (`VmRSS`), in bytes.
    pub fn rss(&self) -> u64 {
        proc_status_kb(self.child.id(), "VmRSS:") * 1024
    }
}

fn proc_status_kb(pid: u32, key: &str) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or_else(|| panic!("no {key} in /proc/{pid}/status"))
}

impl Drop for ChildServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
