"""torch.distributed / accelerate from a Slurm allocation: one process per task, the environment that
`torchrun` (and so `accelerate launch`) would give each of them, read off Slurm's.

    srun --ntasks-per-node 8 --nodes 2 python -m robot_dift.launch.slurm -- robot-dift train stage1 ...

Every task runs the command with RANK = SLURM_PROCID, WORLD_SIZE = SLURM_NTASKS, LOCAL_RANK =
SLURM_LOCALID, NODE_RANK = SLURM_NODEID, MASTER_ADDR = the allocation's first host (`scontrol show
hostnames $SLURM_JOB_NODELIST`) and MASTER_PORT derived from the job id (so two jobs sharing a node
use different ports, and a requeued job the same one). accelerate then forms its process group from
these (NCCL on GPUs, gloo on CPUs) exactly as under `accelerate launch --multi_gpu`; with one task the
command runs unchanged. `robot-dift submit` and the grid's Slurm executor start training this way.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Mapping

from robot_dift.errors import UserFacingError

PORT_BASE, PORT_SPAN = 20000, 20000  # MASTER_PORT = PORT_BASE + job id mod PORT_SPAN


class SlurmEnvError(UserFacingError, RuntimeError):
    """Slurm's environment is missing or inconsistent (not inside an allocation, no scontrol)."""


def _int(env: Mapping[str, str], name: str) -> int:
    try:
        return int(env[name])
    except KeyError:
        raise SlurmEnvError(
            f"{name} is not set: not inside a Slurm job step (run under srun or sbatch)"
        ) from None
    except ValueError:
        raise SlurmEnvError(f"{name}={env[name]!r} is not an integer") from None


def hostnames(nodelist: str) -> list[str]:
    """A Slurm node list (`node[01-03],gpu7`) as host names, through `scontrol show hostnames`."""
    if not any(c in nodelist for c in "[],"):
        return [nodelist]  # one host: nothing to expand
    scontrol = shutil.which("scontrol")
    if scontrol is None:
        raise SlurmEnvError(f"expanding the node list {nodelist!r} needs Slurm's scontrol, not on PATH")
    out = subprocess.run(
        [scontrol, "show", "hostnames", nodelist], capture_output=True, text=True, check=False
    )
    if out.returncode != 0 or not out.stdout.split():
        raise SlurmEnvError(f"scontrol show hostnames {nodelist!r} failed: {out.stderr.strip()}")
    return out.stdout.split()


def master_port(job_id: int) -> int:
    return PORT_BASE + job_id % PORT_SPAN


def distributed_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The torchrun variables for this Slurm task ({} for a job step of one task)."""
    env = os.environ if env is None else env
    world = _int(env, "SLURM_NTASKS")
    if world <= 1:
        return {}
    rank, local_rank, node_rank = (_int(env, n) for n in ("SLURM_PROCID", "SLURM_LOCALID", "SLURM_NODEID"))
    nodes = _int(env, "SLURM_JOB_NUM_NODES") if "SLURM_JOB_NUM_NODES" in env else _int(env, "SLURM_NNODES")
    if world % nodes:
        raise SlurmEnvError(
            f"SLURM_NTASKS={world} over {nodes} nodes: give every node the same number of tasks "
            "(--ntasks-per-node), one per GPU"
        )
    nodelist = env.get("SLURM_JOB_NODELIST") or env.get("SLURM_NODELIST")
    if not nodelist:
        raise SlurmEnvError("SLURM_JOB_NODELIST is not set: not inside a Slurm allocation")
    return {
        "RANK": str(rank),
        "WORLD_SIZE": str(world),
        "LOCAL_RANK": str(local_rank),
        "LOCAL_WORLD_SIZE": str(world // nodes),
        "NODE_RANK": str(node_rank),
        "GROUP_RANK": str(node_rank),
        "MASTER_ADDR": hostnames(nodelist)[0],
        "MASTER_PORT": str(master_port(_int(env, "SLURM_JOB_ID"))),
    }


def task_env(threads: int | None = None, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """This process's environment plus the distributed variables (and the CPU threads per task)."""
    base = dict(os.environ if env is None else env)
    if threads is None:
        threads = int(base.get("SLURM_CPUS_PER_TASK", "1") or 1)
    threads_env = {k: str(threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    return {**base, **threads_env, **distributed_env(base)}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--"]:
        argv = argv[1:]
    if not argv:
        print("usage: python -m robot_dift.launch.slurm -- COMMAND [ARGS...]", file=sys.stderr)
        return 2
    return subprocess.run(argv, env=task_env(), check=False).returncode


if __name__ == "__main__":
    sys.exit(main())
