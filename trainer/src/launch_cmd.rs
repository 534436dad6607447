//! `ogd launch --nproc-per-node N [--nnodes M --node-rank R --master-addr HOST --master-port P] --
//! <ogd args>`: this node's N ranks with no MPI (the GPU machines have no MPI runtime), as torchrun
//! starts them: RANK (R * N + local rank), WORLD_SIZE (M * N), LOCAL_RANK, LOCAL_WORLD_SIZE,
//! GROUP_RANK (the node), MASTER_ADDR and MASTER_PORT in each rank's environment, the rest of it
//! (NCCL_*, CUDA_VISIBLE_DEVICES, ...) passed on as given; the ranks of every node meet over TCP at
//! rank 0 (`ogd_parallel::tcp`; NCCL's id goes the same way). SIGTERM, SIGINT and SIGUSR1 are passed
//! on to every rank. A rank that fails takes the others of its node down: they get SIGTERM (they save
//! and stop at the end of their step; see the step loop), then SIGKILL after a grace period; launch
//! exits with the failed rank's status. A rank that failed only because a peer's connection closed
//! exits with status 76 and is named only when no other rank of the node failed within 2 s: the
//! launcher names the rank that went first, not the one that noticed. The other nodes' ranks find
//! out at their next collective (rank 0's TCP group names the rank, node and host that left; a hung
//! one after `parallel.timeout_s`), fail, and their launchers stop in the same way.

use std::process::{Child, Command};
use std::sync::atomic::{AtomicI32, Ordering};
use std::time::{Duration, Instant};

use anyhow::{ensure, Context};

#[derive(clap::Args, Debug)]
pub struct LaunchArgs {
    /// Ranks to start on this node (torchrun's --nproc-per-node).
    #[arg(long = "nproc-per-node", visible_alias = "nproc")]
    pub nproc: usize,
    /// Nodes of the run: one `ogd launch` on each, with the same --nnodes, --master-addr and
    /// --master-port and its own --node-rank.
    #[arg(long, default_value_t = 1)]
    pub nnodes: usize,
    /// This node's place among them, 0 to nnodes - 1; node 0 holds rank 0.
    #[arg(long, default_value_t = 0)]
    pub node_rank: usize,
    /// The address of node 0, where rank 0 listens (this machine for one node).
    #[arg(long, default_value = "127.0.0.1")]
    pub master_addr: String,
    /// Where rank 0 listens [default: a free port, for one node; several need it given].
    #[arg(long)]
    pub master_port: Option<u16>,
    /// Seconds the others get to stop after one rank failed, before SIGKILL.
    #[arg(long, default_value_t = 30)]
    pub grace_s: u64,
    /// The ogd command every rank runs, after `--` (e.g. `-- distill --config JOB.toml`).
    #[arg(last = true, required = true)]
    pub command: Vec<String>,
}

/// How long a rank's lost-peer exit waits for the failure that caused it to be reaped too.
const LOST_PEER_WAIT: Duration = Duration::from_secs(2);

static PENDING: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    PENDING.store(sig, Ordering::SeqCst);
}

fn signal_all(children: &[(usize, Child)], sig: i32) {
    for (_, c) in children {
        // SAFETY: kill(2) on our own children's pids.
        unsafe { libc::kill(c.id() as i32, sig) };
    }
}

/// An exit status as the shell shows it: the code, or 128 + the signal.
fn code_of(s: std::process::ExitStatus) -> i32 {
    use std::os::unix::process::ExitStatusExt;
    s.code().unwrap_or_else(|| 128 + s.signal().unwrap_or(0))
}

pub fn run(a: &LaunchArgs) -> anyhow::Result<u8> {
    ensure!(a.nproc >= 1, "--nproc-per-node must be at least 1");
    ensure!(a.nnodes >= 1, "--nnodes must be at least 1");
    ensure!(a.node_rank < a.nnodes, "--node-rank {} is not below --nnodes {}", a.node_rank, a.nnodes);
    ensure!(a.command.first().is_some_and(|c| c != "launch"), "`ogd launch -- launch ...`: the command for the ranks cannot be launch itself");
    let port = match a.master_port {
        Some(p) => p,
        None if a.nnodes == 1 => std::net::TcpListener::bind(("127.0.0.1", 0)).and_then(|l| l.local_addr()).context("finding a free port for MASTER_PORT")?.port(),
        None => anyhow::bail!("--nnodes {}: give every node's launch the same --master-port (and --master-addr, node 0's address)", a.nnodes),
    };
    let world = a.nnodes * a.nproc;
    let node = format!("node {} of {}", a.node_rank, a.nnodes);
    let exe = std::env::current_exe().context("finding the ogd binary")?;
    // SAFETY: the handler only stores into an atomic.
    unsafe {
        for sig in [libc::SIGTERM, libc::SIGINT, libc::SIGUSR1] {
            libc::signal(sig, on_signal as *const () as libc::sighandler_t);
        }
    }
    let mut children = Vec::with_capacity(a.nproc);
    for local in 0..a.nproc {
        let rank = a.node_rank * a.nproc + local;
        let child = Command::new(&exe)
            .args(&a.command)
            .env("RANK", rank.to_string())
            .env("WORLD_SIZE", world.to_string())
            .env("LOCAL_RANK", local.to_string())
            .env("LOCAL_WORLD_SIZE", a.nproc.to_string())
            .env("GROUP_RANK", a.node_rank.to_string())
            .env("MASTER_ADDR", &a.master_addr)
            .env("MASTER_PORT", port.to_string())
            .spawn()
            .with_context(|| format!("starting rank {rank} ({node}): {} {}", exe.display(), a.command.join(" ")))?;
        children.push((rank, child));
    }
    // Each rank logs the NCCL settings it inherited as it joins (ogd_parallel::data_parallel).
    tracing::info!(ranks = a.nproc, world, node = a.node_rank, nodes = a.nnodes, master = %format!("{}:{port}", a.master_addr), "launched: ogd {}", a.command.join(" "));

    let mut failed: Option<(usize, i32)> = None;
    // A rank that exited because a peer's connection closed (ParallelError::PEER_EXITED) is named
    // only if no other rank's failure shows up within LOST_PEER_WAIT: the rank that went first is
    // the one to name, and the polls do not see exits in the order they happened.
    let mut lost_peer: Option<(usize, i32, Instant)> = None;
    let mut stopped_at: Option<Instant> = None;
    let mut announced = false;
    let mut last_code = 0;
    let stop_others = |children: &[(usize, Child)], rank: usize, code: i32, why: &str| {
        let others = if children.is_empty() { String::new() } else { format!("; stopping the other {} rank(s) of this node", children.len()) };
        eprintln!("ogd launch ({node}): rank {rank} exited with status {code}{why}{others}");
        signal_all(children, libc::SIGTERM);
    };
    while !children.is_empty() {
        let sig = PENDING.swap(0, Ordering::SeqCst);
        if sig != 0 {
            tracing::warn!(signal = sig, "passing the signal on to {} rank(s)", children.len());
            signal_all(&children, sig);
        }
        let mut i = 0;
        while i < children.len() {
            if let Some(status) = children[i].1.try_wait()? {
                let (rank, _) = children.remove(i);
                let code = code_of(status);
                last_code = last_code.max(code);
                // 75: stopped on a signal after saving (the step loop's `Stopped`), not a failure.
                let failure = code != 0 && code != i32::from(crate::train::Stopped::EXIT_CODE);
                if failure && code == i32::from(ogd_parallel::ParallelError::PEER_EXITED) {
                    lost_peer = lost_peer.or(Some((rank, code, Instant::now())));
                } else if failure && failed.is_none() {
                    failed = Some((rank, code));
                }
            } else {
                i += 1;
            }
        }
        if failed.is_none() {
            failed = lost_peer.filter(|(_, _, at)| at.elapsed() > LOST_PEER_WAIT || children.is_empty()).map(|(rank, code, _)| (rank, code));
        }
        if let Some((rank, code)) = failed.filter(|_| !announced) {
            let why = if lost_peer.is_some_and(|(r, ..)| r == rank) { " (a peer's connection closed)" } else { "" };
            stop_others(&children, rank, code, why);
            announced = true;
            stopped_at = Some(Instant::now());
        }
        if stopped_at.is_some_and(|t| t.elapsed() > Duration::from_secs(a.grace_s)) {
            eprintln!("ogd launch ({node}): {} rank(s) still running {} s after the failure; killing them", children.len(), a.grace_s);
            signal_all(&children, libc::SIGKILL);
            stopped_at = None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(match failed {
        Some((rank, code)) => {
            eprintln!("ogd launch ({node}): failed (rank {rank}, status {code})");
            code.clamp(1, 255) as u8
        }
        None => last_code.clamp(0, 255) as u8,
    })
}
