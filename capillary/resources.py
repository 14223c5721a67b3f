"""Will the rest of a run fit?  Memory and disk estimates from the mesh's dof counts.

:func:`preflight` runs at the start of the flow stage and of every transport
point, before anything is assembled (collective, the verdict identical on
every rank):

* memory: the stage's peak resident memory per rank is ``base + k * dofs /
  ranks`` (:class:`MemoryModel`, measured per problem and solver:
  :data:`MEMORY`); the ranks sharing a node (``COMM_TYPE_SHARED``) add up and
  are compared with that node's available memory (MemAvailable of
  /proc/meminfo, or the cgroup's headroom if smaller, plus what the ranks
  hold already; :data:`MEMORY_LIMIT_ENV` overrides it).  A stage that would
  not fit is refused with :class:`ResourceError`, naming the element sizes
  that would fit (dofs scale as h^-3);
* disk: bytes per dof of every output (:class:`DiskModel`, :data:`DISK`);
  the rest of the run's output is estimated, logged with the free space of
  the run directory's filesystem, and refused if it exceeds it.

The dof counts are exact when the mesh stage recorded its edge counts
(:func:`mesh_counts`), else estimated from cells and vertices (Euler).
docs/pipeline.md, *Memory and disk*, has the measurements behind the
coefficients.
"""

from __future__ import annotations

import math
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from mpi4py import MPI

from capillary.log import get_logger
from capillary.pipeline import PipelineError

_log = get_logger("resources")

#: environment variable: the memory (GB) the run's ranks on one node may use
#: together, instead of MemAvailable / the cgroup limit (``inf``: no check)
MEMORY_LIMIT_ENV = "CAPILLARY_MEMORY_LIMIT_GB"
MB = 1024.0**2
GB = 1024.0**3


class ResourceError(PipelineError):
    """A stage that would not fit in memory or on disk, or a full disk (exit 2)."""


# ------------------------------------------------------------- dof counts


@dataclass(frozen=True)
class MeshCounts:
    """Global entity counts of the villus mesh (the mesh stage's result).
    The lumen and tissue counts are None for a mesh stage that did not record
    them (then estimated by the lumen cell fraction)."""

    cells: int
    vertices: int
    lumen_cells: int
    edges: int | None = None
    lumen_vertices: int | None = None
    lumen_edges: int | None = None
    tissue_vertices: int | None = None
    tissue_edges: int | None = None

    @classmethod
    def from_result(cls, res: dict) -> "MeshCounts":
        names = ("cells", "vertices", "lumen_cells", "edges", "lumen_vertices", "lumen_edges", "tissue_vertices",
                 "tissue_edges")
        return cls(**{k: res.get(k) for k in names})


@dataclass(frozen=True)
class DofCounts:
    """Unknowns of the run's problems: Stokes P2-P1 on the lumen, and the O2
    problems on the villus (``full``), the lumen (``flow``) and the tissue
    (``max``) at the transport degree; ``villus_p2`` / ``lumen_p2`` /
    ``tissue_p2`` are the P2 counts whatever the degree (the disk model's)."""

    stokes: int
    full: int
    flow: int
    max: int
    villus_p2: int
    lumen_p2: int
    tissue_p2: int


def euler_edges(vertices: float, cells: float) -> float:
    """Edges of a tetrahedral mesh of a ball, V + C (Euler: E = V + C + F_b/2 - 1;
    the boundary term F_b/2 is left out, 2 % of the P2 count on the demo's villus)."""
    return vertices + cells


def dof_counts(c: MeshCounts, degree: int) -> DofCounts:
    """Exact counts from vertices and edges (P1 = V, P2 = V + E); a part whose
    counts were not recorded takes the villus's, scaled by its cell fraction."""
    edges = c.edges if c.edges is not None else euler_edges(c.vertices, c.cells)
    f = c.lumen_cells / c.cells

    def part(v, e, frac):
        if v is not None and e is not None:
            return v, e
        return frac * c.vertices, frac * edges

    vl, el = part(c.lumen_vertices, c.lumen_edges, f)
    vt, et = part(c.tissue_vertices, c.tissue_edges, 1.0 - f)

    def p(v, e):
        return int(round(v + e if degree == 2 else v))

    return DofCounts(stokes=int(round(3 * (vl + el) + vl)), full=p(c.vertices, edges), flow=p(vl, el),
                     max=p(vt, et), villus_p2=int(round(c.vertices + edges)), lumen_p2=int(round(vl + el)),
                     tissue_p2=int(round(vt + et)))


def mesh_counts(vm) -> dict:
    """Global vertex and edge counts of the villus, its lumen and its tissue
    (collective; the mesh stage's result): P1 dofs = vertices, P2 = vertices + edges."""
    from capillary.geometry import tags
    from capillary.mesh import extract

    out = {}
    for prefix, msh in (("", vm.mesh), ("lumen_", extract(vm, tags.LUMEN).mesh),
                        ("tissue_", extract(vm, tags.TISSUE).mesh)):
        msh.topology.create_entities(1)
        out[f"{prefix}vertices"] = msh.topology.index_map(0).size_global
        out[f"{prefix}edges"] = msh.topology.index_map(1).size_global
    return out


# ----------------------------------------------------------------- memory


@dataclass(frozen=True)
class MemoryModel:
    """Peak resident memory of one rank during a stage (or point):
    ``base_mb + mb_per_mdof * dofs / ranks / 1e6`` (MB)."""

    what: str
    base_mb: float
    mb_per_mdof: float


def rank_peak_mb(model: MemoryModel, dofs: float, ranks: int) -> float:
    return model.base_mb + model.mb_per_mdof * dofs / ranks / 1e6


def node_peak_mb(model: MemoryModel, dofs: float, ranks: int, node_ranks: int) -> float:
    """The peaks of the ``node_ranks`` ranks (of ``ranks``) that share a node, added."""
    return node_ranks * rank_peak_mb(model, dofs, ranks)


def size_factor(model: MemoryModel, dofs: float, ranks: int, node_ranks: int, available_mb: float) -> float | None:
    """Smallest factor s >= 1 by which every element size must grow for a node
    to fit (dofs ~ h^-3), or None if even no dofs would not fit (the ranks'
    base alone exceeds ``available_mb``)."""
    room = available_mb / node_ranks - model.base_mb
    if room <= 0:
        return None
    fit = room * ranks * 1e6 / model.mb_per_mdof
    return max(1.0, (dofs / fit) ** (1.0 / 3.0))


# Measured 2026-12-16 on this 2-core / 24 GB machine (DOLFINx 0.11, PETSc 3.24, MPICH), the branched
# villus of examples/demo.toml at mesh.wall_size = 1.0, 0.74, 0.55 um, mesh.size = 2.675 wall_size,
# curvature 0 (60k, 142k, 330k tetrahedra), P2 oxygen, sweep [0.5, 20] Pa, vtx and figures off, on 1
# and 2 ranks (`mpirun -n 2 python -m capillary run`): the manifest's peak_rss_mb (each rank's VmHWM,
# reset when the stage or point starts) against the stage's dofs; base + k * dofs / ranks fitted to the
# largest rank's peak and raised so that the line is above every run (docs/pipeline.md has the table).
#: (problem, solver) -> model; problems: "stokes" (flow stage: Stokes dofs), "o2" (a transport point
#: dP_<v>: full + flow dofs, both problems are held), "o2_max" (the point max: its dofs)
MEMORY: dict[tuple[str, str], MemoryModel] = {
    ("stokes", "fieldsplit"): MemoryModel("Stokes P2-P1 (MINRES + GAMG)", 500.0, 2000.0),
    ("stokes", "mumps"): MemoryModel("Stokes P2-P1 (MUMPS)", 500.0, 8000.0),
    ("o2", "iterative"): MemoryModel("O2 full + flow-limited (GMRES + ASM/ILU)", 500.0, 4000.0),
    ("o2", "mumps"): MemoryModel("O2 full + flow-limited (MUMPS)", 500.0, 8000.0),
    ("o2_max", "iterative"): MemoryModel("O2 N_max (GMRES + ASM/ILU)", 500.0, 2000.0),
    ("o2_max", "mumps"): MemoryModel("O2 N_max (MUMPS)", 500.0, 6000.0),
}


def memory_problems(config, stage: str, point_id: str | None, dofs: DofCounts) -> list[tuple[str, MemoryModel, int]]:
    """[(label, model, dofs)] of the stage (point) about to run: the flow stage's
    first, then (at the flow stage) the transport points' for information."""
    fs, ts = config.flow.solver, config.transport.solver
    o2 = ("transport", MEMORY[("o2", ts)], dofs.full + dofs.flow)
    o2_max = ("transport max", MEMORY[("o2_max", ts)], dofs.max)
    if stage == "flow":
        return [("flow", MEMORY[("stokes", fs)], dofs.stokes), o2, o2_max]
    return [o2_max] if point_id == "max" else [o2]


# ------------------------------------------------------- available memory


def parse_meminfo(text: str, key: str = "MemAvailable") -> float | None:
    """A /proc/meminfo field in MB."""
    m = re.search(rf"^{key}:\s+(\d+)\s*kB", text, re.M)
    return int(m.group(1)) / 1024.0 if m else None


def cgroup_headroom_mb(limit: str, current: str) -> float | None:
    """memory.max - memory.current (MB); None for an unlimited ("max") cgroup."""
    limit = limit.strip()
    if not limit or limit == "max" or not limit.isdigit():
        return None
    return max(0.0, (int(limit) - int(current.strip() or 0)) / MB)


def cgroup_dirs(proc_cgroup: str, root: str = "/sys/fs/cgroup") -> list[Path]:
    """The cgroup v2 directories of this process, innermost first (from
    /proc/self/cgroup's ``0::/path`` line), up to ``root``."""
    m = re.search(r"^0::(/\S*)$", proc_cgroup, re.M)
    rel = Path(m.group(1) if m else "/")
    out = [Path(root) / rel.relative_to("/")] + [Path(root) / p.relative_to("/") for p in rel.parents]
    return list(dict.fromkeys(out))


def _read(path) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


def available_memory_mb() -> tuple[float, str]:
    """(MB this node can still give, what the figure is): MemAvailable, or the
    smallest headroom of this process's cgroups if smaller."""
    best, source = parse_meminfo(_read("/proc/meminfo")), "MemAvailable"
    for d in cgroup_dirs(_read("/proc/self/cgroup")):
        room = cgroup_headroom_mb(_read(d / "memory.max"), _read(d / "memory.current"))
        if room is not None and (best is None or room < best):
            best, source = room, f"cgroup limit {d / 'memory.max'}"
    if best is None:  # pragma: no cover - not Linux
        return math.inf, "unknown (no /proc/meminfo)"
    return best, source


def memory_limit_override(env: dict | None = None) -> float | None:
    """:data:`MEMORY_LIMIT_ENV` in MB, or None if unset."""
    raw = (os.environ if env is None else env).get(MEMORY_LIMIT_ENV, "").strip()
    if not raw:
        return None
    try:
        gb = float(raw)
    except ValueError:
        gb = -1.0
    if not gb > 0:
        raise ResourceError(f"{MEMORY_LIMIT_ENV}={raw!r}: expected a memory size in GB > 0 (inf: no check)")
    return gb * 1024.0


def rss_mb() -> float:
    """This process's resident memory now (MB)."""
    return parse_meminfo(_read("/proc/self/status"), "VmRSS") or 0.0


@dataclass(frozen=True)
class NodeMemory:
    """One node of the run: its name, how many ranks it holds, the memory they may use (MB)."""

    name: str
    ranks: int
    available_mb: float
    source: str


def node_memory(comm: MPI.Comm) -> list[NodeMemory]:
    """Every node of ``comm`` (collective; the same list on every rank).  The
    available memory counts what the node's ranks hold now (a stage's peak
    includes it) unless :data:`MEMORY_LIMIT_ENV` gives it."""
    node = comm.Split_type(MPI.COMM_TYPE_SHARED)
    try:
        held = node.allreduce(rss_mb(), op=MPI.SUM)
        info, error = None, None
        if node.rank == 0:
            try:
                limit = memory_limit_override()
                if limit is not None:
                    info = (MPI.Get_processor_name(), node.size, limit, MEMORY_LIMIT_ENV)
                else:
                    avail, source = available_memory_mb()
                    info = (MPI.Get_processor_name(), node.size, avail + held,
                            f"{source}, plus the {held / 1024:.2f} GB its ranks hold")
            except ResourceError as exc:
                error = str(exc)
    finally:
        node.Free()
    gathered = comm.allgather((info, error))
    bad = next((e for _, e in gathered if e), None)
    if bad:
        raise ResourceError(bad)
    return [NodeMemory(*i) for i, _ in gathered if i is not None]


def worst_node(model: MemoryModel, dofs: float, ranks: int, nodes: list[NodeMemory]) -> tuple[NodeMemory, float]:
    """(the node with the largest estimate / available ratio, its estimate in MB)."""
    def ratio(n):
        return node_peak_mb(model, dofs, ranks, n.ranks) / n.available_mb

    n = max(nodes, key=lambda n: (ratio(n), n.name))
    return n, node_peak_mb(model, dofs, ranks, n.ranks)


def _gb(mb: float) -> str:
    return f"{mb / 1024:.2f} GB"


def memory_message(stage: str, model: MemoryModel, dofs: int, ranks: int, node: NodeMemory, need_mb: float,
                   wall_size: float, size: float) -> str:
    """The one-paragraph refusal of a stage that would not fit in memory."""
    s = size_factor(model, dofs, ranks, node.ranks, node.available_mb)
    if s is None:
        fix = (f"no mesh would fit: the {node.ranks} ranks' base alone is {_gb(node.ranks * model.base_mb)}; "
               "run fewer ranks per node")
    else:
        fix = (f"mesh.wall_size >= {wall_size * s:.3g} um and mesh.size >= {size * s:.3g} um would fit "
               f"(dofs scale as h^-3: {dofs / s**3:,.0f} dofs), or spread the ranks over more nodes")
    return (f"{stage} stage refused: not enough memory: {model.what} with {dofs:,} dofs on {ranks} rank(s) needs "
            f"an estimated {_gb(need_mb)} on node {node.name} ({node.ranks} rank(s) there, "
            f"{_gb(need_mb / node.ranks)} each), more than the {_gb(node.available_mb)} available there "
            f"({node.source}); {fix}. {MEMORY_LIMIT_ENV} sets the memory available per node (inf: no check).")


# ------------------------------------------------------------------- disk


@dataclass(frozen=True)
class DiskModel:
    """Bytes written per P2 dof of each output's domain (measured at P2; a P1
    run writes less), and per run for the post-processing."""

    flow_bp: float        #: flow/flow.bp, per Stokes dof
    velocity_bp: float    #: flow/velocity.bp, per villus P2 dof
    flow_vtx: float       #: flow/vtx, per Stokes dof
    max_bp: float         #: transport/max/c_max.bp, per tissue P2 dof
    max_vtx: float        #: transport/max/vtx, per tissue P2 dof
    point_bp: float       #: transport/dP_<v>/c.bp, per villus P2 dof
    point_vtx: float      #: transport/dP_<v>/vtx, per villus P2 dof
    summary: float        #: postprocess/summary.json (bytes)
    figures: float        #: postprocess/figures (bytes)


#: measured with `du -sb` of the stage directories of the runs of :data:`MEMORY` (and the same runs with
#: vtx and figures on), 1 and 2 ranks; the largest bytes per dof seen (docs/pipeline.md)
DISK = DiskModel(flow_bp=200.0, velocity_bp=300.0, flow_vtx=200.0, max_bp=200.0, max_vtx=200.0,
                 point_bp=250.0, point_vtx=250.0, summary=2e4, figures=2e6)


def disk_estimate(d: DofCounts, points: list[str], flow: bool, vtx: bool, figures: bool,
                  model: DiskModel = DISK) -> dict[str, float]:
    """Bytes the rest of a run writes, by stage: the flow stage if ``flow``,
    the transport ``points`` still to compute (ids; ``max`` is the N_max one),
    and the post-processing."""
    out: dict[str, float] = {}
    if flow:
        out["flow"] = (model.flow_bp + vtx * model.flow_vtx) * d.stokes + model.velocity_bp * d.villus_p2
    n_dp = sum(p != "max" for p in points)
    t = n_dp * (model.point_bp + vtx * model.point_vtx) * d.villus_p2
    if "max" in points:
        t += (model.max_bp + vtx * model.max_vtx) * d.tissue_p2
    if points:
        out["transport"] = t
    out["postprocess"] = model.summary + figures * model.figures
    return out


def _human(b: float) -> str:
    for unit, k in (("GB", GB), ("MB", MB), ("kB", 1024.0)):
        if b >= k:
            return f"{b / k:.3g} {unit}"
    return f"{b:.0f} B"


def disk_free(path: Path) -> float:
    """Free bytes of the filesystem holding ``path`` (for this user)."""
    return float(shutil.disk_usage(path).free)


def disk_line(parts: dict[str, float], n_points: int, free: float, run_dir: Path) -> str:
    detail = ", ".join(f"{k}{f' ({n_points} points)' if k == 'transport' else ''} {_human(v)}"
                       for k, v in parts.items())
    return (f"disk: the rest of this run writes about {_human(sum(parts.values()))} ({detail}); "
            f"{_human(free)} free on the filesystem of {run_dir}")


#: {run directory: bytes the rest of the run needs, at the last preflight} (for the disk-full message)
_NEEDED: dict[str, float] = {}
#: (run directory, stage) already logged at INFO by this process
_LOGGED: set[tuple[str, str]] = set()


def disk_needed(run_dir) -> float | None:
    """The last estimate of the bytes the rest of the run in ``run_dir`` needs."""
    return _NEEDED.get(str(run_dir))


def human_bytes(b: float) -> str:
    return _human(b)


# ------------------------------------------------------------- preflight


def _pending_points(ctx) -> list[str]:
    entry = ctx.manifest["stages"].get("transport") or {}
    done = {pid for pid, p in entry.get("points", {}).items() if p.get("status") == "complete"}
    if ctx.stage == "flow":
        from capillary.stages import transport_points

        return [p.id for p in transport_points(ctx.config)]
    order = entry.get("order") or [ctx.point.id]
    return [pid for pid in order if pid not in done or pid == ctx.point.id]


def preflight(ctx) -> None:
    """Refuse (:class:`ResourceError` on every rank) the stage or point about
    to run if it would not fit in memory, or the rest of the run if it would
    not fit on disk; log both estimates (rank 0).  Collective."""
    cfg, comm = ctx.config, ctx.comm
    dofs = dof_counts(MeshCounts.from_result(ctx.result("mesh")), cfg.transport.degree)
    nodes = node_memory(comm)
    first = (str(ctx.run_dir), ctx.stage) not in _LOGGED
    _LOGGED.add((str(ctx.run_dir), ctx.stage))
    info = _log.info if first else _log.debug
    lines = []
    for i, (label, model, n) in enumerate(memory_problems(cfg, ctx.stage, ctx.point and ctx.point.id, dofs)):
        node, need = worst_node(model, n, comm.size, nodes)
        msg = memory_message(label, model, n, comm.size, node, need, cfg.mesh.wall_size, cfg.mesh.size)
        if need > node.available_mb:
            if i == 0:
                raise ResourceError(msg)
            _log.warning("%s will be refused: %s", label, msg)
        lines.append(f"{label} {_gb(need / node.ranks)} per rank ({n:,} dofs)")
    worst = min(nodes, key=lambda n: n.available_mb / n.ranks)
    info("memory: estimated peak %s; %s available on node %s (%d rank(s))", ", ".join(lines),
         _gb(worst.available_mb), worst.name, worst.ranks)
    points = _pending_points(ctx)
    parts = disk_estimate(dofs, points, ctx.stage == "flow", cfg.output.vtx, cfg.output.figures)
    need = sum(parts.values())
    free = ctx.on_root(lambda: disk_free(ctx.run_dir))
    _NEEDED[str(ctx.run_dir)] = need
    line = disk_line(parts, len(points), free, ctx.run_dir)
    if need > free:
        raise ResourceError(f"{ctx.stage} stage refused: not enough disk space: {line.removeprefix('disk: ')}; "
                            "free some space (or use another --out) and run again: the run resumes here")
    info("%s", line)


__all__ = ["ResourceError", "MeshCounts", "DofCounts", "MemoryModel", "DiskModel", "NodeMemory", "MEMORY", "DISK",
           "MEMORY_LIMIT_ENV", "dof_counts", "euler_edges", "mesh_counts", "rank_peak_mb", "node_peak_mb",
           "size_factor", "memory_problems", "memory_message", "worst_node", "node_memory", "disk_estimate",
           "disk_free", "disk_needed", "preflight", "parse_meminfo", "cgroup_headroom_mb", "cgroup_dirs",
           "memory_limit_override", "available_memory_mb"]
