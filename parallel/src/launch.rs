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
    pub launcher: Launcher,
}

impl World {
    pub fn single() -> World {
        World { rank: 0, world_size: 1, local_rank: 0, local_world_size: 1, launcher: Launcher::Single }
    }

    /// Read the layout from the environment of this process.
    pub fn from_env() -> Result<World> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// Read the layout through `get` (the environment, or a map in tests). Launchers are tried in a
    /// fixed order; the first whose rank and size variables are both set wins.
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<World> {
        // (launcher, rank, size, local rank, local size)
        const SCHEMES: &[(Launcher, &str, &str, &str, &str)] = &[
            (Launcher::OpenMpi, "OMPI_COMM_WORLD_RANK", "OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_LOCAL_RANK", "OMPI_COMM_WORLD_LOCAL_SIZE"),
            (Launcher::Pmi, "PMI_RANK", "PMI_SIZE", "MPI_LOCALRANKID", "MPI_LOCALNRANKS"),
            (Launcher::Slurm, "SLURM_PROCID", "SLURM_NTASKS", "SLURM_LOCALID", "SLURM_NTASKS_PER_NODE"),
            (Launcher::Torchrun, "RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE"),
        ];
        let num = |var: &'static str| -> Result<Option<usize>> {
            match get(var) {
                None => Ok(None),
                Some(v) => v.trim().parse::<usize>().map(Some).map_err(|_| ParallelError::BadEnv {
                    var,
                    value: v,
                    expected: "a non-negative integer",
                }),
            }
        };
        for &(launcher, rank_var, size_var, local_var, local_size_var) in SCHEMES {
            let (Some(rank), Some(world_size)) = (num(rank_var)?, num(size_var)?) else { continue };
            if world_size == 0 || rank >= world_size {
                return Err(ParallelError::BadLayout { launcher: launcher.name(), rank, world_size });
            }
            // Slurm's per-node count can be "2(x3)"; when it does not parse, assume one node.
            let local_world_size = num(local_size_var).ok().flatten().unwrap_or(world_size);
            let local_rank = num(local_var)?.unwrap_or(rank % local_world_size.max(1));
            return Ok(World { rank, world_size, local_rank, local_world_size, launcher });
        }
        Ok(World::single())
    }

    pub fn is_main(&self) -> bool {
        self.rank == 0
    }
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
    fn bad_values_name_the_variable() {
        let e = world(&[("RANK", "x"), ("WORLD_SIZE", "2")]).unwrap_err().to_string();
        assert!(e.contains("RANK") && e.contains("\"x\""), "{e}");
        let e = world(&[("SLURM_PROCID", "4"), ("SLURM_NTASKS", "4")]).unwrap_err().to_string();
        assert!(e.contains("Slurm") && e.contains("rank 4"), "{e}");
    }
}
