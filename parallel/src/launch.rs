//! The rank layout of this process, as its launcher describes it in the environment.

use crate::{ParallelError, Result};

/// Who started this process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Launcher {
    /// Open MPI's mpirun (`OMPI_COMM_WORLD_*`).
    OpenMpi,
    /// A PMI launcher: MPICH/Intel MPI's mpiexec (`PMI_RANK`, `PMI_SIZE`).
    Pmi,
    /// Slurm's srun (`SLURM_PROCID`, `SLURM_NTASKS`).
    Slurm,
    /// torchrun or any launcher that sets `RANK` and `WORLD_SIZE`.
    Torchrun,
    /// Started by hand: one rank.
    Single,
}

impl Launcher {
    pub fn name(self) -> &'static str {
        match self {
            Launcher::OpenMpi => "mpirun (Open MPI)",
            Launcher::Pmi => "PMI",
            Launcher::Slurm => "Slurm",
            Launcher::Torchrun => "torchrun",
            Launcher::Single => "single process",
        }
    }
}

/// This process's place among the ranks of the run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct World {
    pub rank: usize,
    pub world_size: usize,
    /// Rank among the processes of this node: picks the GPU.
    pub local_rank: usize,
    pub local_world_size: usize,
    /// Which node (machine) of the run this process is on: torchrun's GROUP_RANK, Slurm's
    /// SLURM_NODEID; else counted from the rank as if every node ran `local_world_size` ranks.
    pub node_rank: usize,
    pub launcher: Launcher,
}

/// torchrun's default rendezvous port, and the base of the one a Slurm job derives from its id.
pub const DEFAULT_PORT: u16 = 29500;

impl World {
    pub fn single() -> World {
        World { rank: 0, world_size: 1, local_rank: 0, local_world_size: 1, node_rank: 0, launcher: Launcher::Single }
    }

    /// Read the layout from the environment of this process.
    pub fn from_env() -> Result<World> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// Read the layout through `get` (the environment, or a map in tests). Launchers are tried in a
    /// fixed order; the first whose rank and size variables are both set wins. torchrun-style
    /// variables come before Slurm's: `ogd launch` inside an allocation sets RANK for ranks that
    /// also inherit the batch shell's SLURM_PROCID.
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<World> {
        // (launcher, rank, size, local rank, local size, node rank)
        const SCHEMES: &[(Launcher, &str, &str, &str, &str, &str)] = &[
            (Launcher::OpenMpi, "OMPI_COMM_WORLD_RANK", "OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_LOCAL_RANK", "OMPI_COMM_WORLD_LOCAL_SIZE", ""),
            (Launcher::Pmi, "PMI_RANK", "PMI_SIZE", "MPI_LOCALRANKID", "MPI_LOCALNRANKS", ""),
            (Launcher::Torchrun, "RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "GROUP_RANK"),
            (Launcher::Slurm, "SLURM_PROCID", "SLURM_NTASKS", "SLURM_LOCALID", "", "SLURM_NODEID"),
        ];
        let num = |var: &'static str| -> Result<Option<usize>> {
            if var.is_empty() {
                return Ok(None);
            }
            match get(var) {
                None => Ok(None),
                Some(v) => v.trim().parse::<usize>().map(Some).map_err(|_| ParallelError::BadEnv {
                    var,
                    value: v,
                    expected: "a non-negative integer",
                }),
            }
        };
        for &(launcher, rank_var, size_var, local_var, local_size_var, node_var) in SCHEMES {
            let (Some(rank), Some(world_size)) = (num(rank_var)?, num(size_var)?) else { continue };
            if world_size == 0 || rank >= world_size {
                return Err(ParallelError::BadLayout { launcher: launcher.name(), rank, world_size });
            }
            let node = num(node_var)?;
            let local_world_size = match launcher {
                // SLURM_TASKS_PER_NODE: "2(x3),1" is 2 tasks on each of the first three nodes, then 1.
                Launcher::Slurm => get("SLURM_TASKS_PER_NODE").and_then(|t| tasks_on_node(&t, node.unwrap_or(0))),
                _ => num(local_size_var)?,
            }
            .unwrap_or(world_size)
            .max(1);
            let local_rank = num(local_var)?.unwrap_or(rank % local_world_size);
            let node_rank = node.unwrap_or(rank / local_world_size);
            return Ok(World { rank, world_size, local_rank, local_world_size, node_rank, launcher });
        }
        Ok(World::single())
    }

    pub fn is_main(&self) -> bool {
        self.rank == 0
    }

    /// Where rank 0 listens for the others (the TCP group of torchrun-style and Slurm ranks):
    /// MASTER_ADDR and MASTER_PORT when set; under Slurm without them, the first host of the job's
    /// node list and DEFAULT_PORT + SLURM_JOB_ID % 10000, the same on every rank of the job.
    pub fn rendezvous(&self, get: impl Fn(&str) -> Option<String>) -> Result<(String, u16)> {
        let port = match get("MASTER_PORT") {
            Some(p) => p.trim().parse::<u16>().map_err(|_| ParallelError::BadEnv { var: "MASTER_PORT", value: p, expected: "a TCP port number" })?,
            None if self.launcher == Launcher::Slurm => match get("SLURM_JOB_ID") {
                Some(j) => DEFAULT_PORT + (j.trim().parse::<u64>().map_err(|_| ParallelError::BadEnv { var: "SLURM_JOB_ID", value: j, expected: "a job number" })? % 10000) as u16,
                None => DEFAULT_PORT,
            },
            None => return Err(ParallelError::Peer(format!("{} ranks from RANK/WORLD_SIZE, but MASTER_PORT is not set (`ogd launch` sets it)", self.world_size))),
        };
        if let Some(a) = get("MASTER_ADDR") {
            return Ok((a, port));
        }
        if self.launcher == Launcher::Slurm {
            for var in ["SLURM_STEP_NODELIST", "SLURM_JOB_NODELIST", "SLURM_NODELIST"] {
                if let Some(list) = get(var) {
                    let host = first_host(&list).ok_or(ParallelError::BadEnv { var, value: list.clone(), expected: "a Slurm host list such as node[01-04]" })?;
                    return Ok((host, port));
                }
            }
            return Err(ParallelError::Peer("Slurm ranks without MASTER_ADDR or SLURM_JOB_NODELIST: set MASTER_ADDR to the first node's address".into()));
        }
        Err(ParallelError::Peer(format!("{} ranks from RANK/WORLD_SIZE, but MASTER_ADDR is not set (`ogd launch` sets it)", self.world_size)))
    }
}

/// The first host of a Slurm host list: `node[01-04,07],login1` -> `node01`, `rack[1-2]-gpu[3,5]`
/// -> `rack1-gpu3`.
pub fn first_host(list: &str) -> Option<String> {
    let (mut host, mut rest) = (String::new(), list.trim());
    loop {
        let cut = rest.find([',', '[']).unwrap_or(rest.len());
        host.push_str(&rest[..cut]);
        rest = &rest[cut..];
        if !rest.starts_with('[') {
            break;
        }
        let close = rest.find(']')?;
        let first = rest[1..close].split([',', '-']).next()?.trim();
        if first.is_empty() {
            return None;
        }
        host.push_str(first);
        rest = &rest[close + 1..];
    }
    (!host.is_empty()).then_some(host)
}

/// Tasks on node `node` by SLURM_TASKS_PER_NODE (`2(x3),1`).
fn tasks_on_node(spec: &str, node: usize) -> Option<usize> {
    let mut counts = Vec::new();
    for part in spec.split(',') {
        let (n, times) = match part.split_once("(x") {
            Some((n, t)) => (n, t.strip_suffix(')')?.parse::<usize>().ok()?),
            None => (part, 1),
        };
        let n = n.trim().parse::<usize>().ok()?;
        counts.extend(std::iter::repeat_n(n, times));
    }
    counts.get(node).copied()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn world(vars: &[(&str, &str)]) -> Result<World> {
        let m: HashMap<String, String> = vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        World::from_lookup(|k| m.get(k).cloned())
    }

    #[test]
    fn no_launcher_is_one_rank() {
        assert_eq!(world(&[]).unwrap(), World::single());
    }

    #[test]
    fn open_mpi_wins_over_torchrun() {
        let w = world(&[
            ("OMPI_COMM_WORLD_RANK", "1"),
            ("OMPI_COMM_WORLD_SIZE", "2"),
            ("OMPI_COMM_WORLD_LOCAL_RANK", "1"),
            ("OMPI_COMM_WORLD_LOCAL_SIZE", "2"),
            ("RANK", "0"),
            ("WORLD_SIZE", "8"),
        ])
        .unwrap();
        assert_eq!((w.rank, w.world_size, w.local_rank, w.launcher), (1, 2, 1, Launcher::OpenMpi));
    }

    #[test]
    fn torchrun_local_rank_defaults_from_rank() {
        let w = world(&[("RANK", "5"), ("WORLD_SIZE", "8"), ("LOCAL_WORLD_SIZE", "4")]).unwrap();
        assert_eq!((w.local_rank, w.local_world_size), (1, 4));
    }

    #[test]
    fn torchrun_variables_win_over_the_allocation_s_slurm_ones() {
        let w = world(&[("SLURM_PROCID", "0"), ("SLURM_NTASKS", "2"), ("RANK", "3"), ("WORLD_SIZE", "4"), ("LOCAL_RANK", "1"), ("LOCAL_WORLD_SIZE", "2"), ("GROUP_RANK", "1")]).unwrap();
        assert_eq!((w.rank, w.world_size, w.local_rank, w.node_rank, w.launcher), (3, 4, 1, 1, Launcher::Torchrun));
    }

    #[test]
    fn slurm_ranks_meet_at_the_first_node_of_the_job() {
        let vars = [("SLURM_PROCID", "3"), ("SLURM_NTASKS", "4"), ("SLURM_LOCALID", "1"), ("SLURM_NODEID", "1"), ("SLURM_TASKS_PER_NODE", "2(x2)"), ("SLURM_JOB_NODELIST", "gpu[07-08]"), ("SLURM_JOB_ID", "123456")];
        let w = world(&vars).unwrap();
        assert_eq!((w.rank, w.world_size, w.local_rank, w.local_world_size, w.node_rank, w.launcher), (3, 4, 1, 2, 1, Launcher::Slurm));
        let m: HashMap<String, String> = vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        assert_eq!(w.rendezvous(|k| m.get(k).cloned()).unwrap(), ("gpu07".to_string(), 29500 + 3456));
        // MASTER_ADDR / MASTER_PORT, when the user sets them, win.
        let mut m2 = m.clone();
        m2.extend([("MASTER_ADDR".to_string(), "10.0.0.1".to_string()), ("MASTER_PORT".to_string(), "4000".to_string())]);
        assert_eq!(w.rendezvous(|k| m2.get(k).cloned()).unwrap(), ("10.0.0.1".to_string(), 4000));
        let e = w.rendezvous(|k| if k == "SLURM_JOB_NODELIST" { Some("[".into()) } else { m.get(k).cloned() }).unwrap_err().to_string();
        assert!(e.contains("SLURM_JOB_NODELIST"), "{e}");
    }

    #[test]
    fn host_lists_and_task_counts_parse() {
        assert_eq!(first_host("node[01-04,07],login1").as_deref(), Some("node01"));
        assert_eq!(first_host("rack[1-2]-gpu[3,5]").as_deref(), Some("rack1-gpu3"));
        assert_eq!(first_host("a,b").as_deref(), Some("a"));
        assert_eq!(first_host("n[").as_deref(), None);
        assert_eq!(tasks_on_node("2(x3),1", 3), Some(1));
        assert_eq!(tasks_on_node("2(x3),1", 1), Some(2));
        assert_eq!(tasks_on_node("4", 0), Some(4));
        assert_eq!(tasks_on_node("x", 0), None);
    }

    #[test]
    fn bad_values_name_the_variable() {
        let e = world(&[("RANK", "x"), ("WORLD_SIZE", "2")]).unwrap_err().to_string();
        assert!(e.contains("RANK") && e.contains("\"x\""), "{e}");
        let e = world(&[("SLURM_PROCID", "4"), ("SLURM_NTASKS", "4")]).unwrap_err().to_string();
        assert!(e.contains("Slurm") && e.contains("rank 4"), "{e}");
    }
}
