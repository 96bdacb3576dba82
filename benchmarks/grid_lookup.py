"""Can the planner's 3-D grid lookups be made faster, bit for bit? A probe (issue 31; JSON output,
never a timed test).

The profile of a lockstep suite puts ``grid_sample`` among planning's largest costs, and its 3-D
CPU kernel is a scalar loop per point (the 2-D one is vectorised). :class:`Trilinear` below
computes the same values as about 25 vectorised ops (the kernel's own float operations in its
order: the source index ``((g + 1) / 2) * (size - 1)`` clipped to the border, the corner weights
``(dx * dy) * dz``, the sum ``((0 + v_0 w_0) + v_1 w_1) + ...`` in the kernel's corner order, the
eight corners of every point gathered by one ``index_select`` from a table padded by one node).
On a generated dev gates course (its ESDF has a 3-D layer, its cost-to-go is 3-D) it measures,
side by side in one process:

* ``lookup``: for each point count of ``--points``, the median time of one lookup in the ESDF's
  3-D layer and in a goal's cost-to-go, ``grid_sample`` vs the gathers, at positions along the
  planner's own samples, and whether the values are bitwise equal;
* ``plan``: the median ``plan()`` time of ``--planners`` with the planner's 3-D lookups of at
  least ``--min-points`` points sent to the gathers (``torch_mppi.grid.grid_values`` patched in
  this process) and without, interleaved, and whether the plans are bitwise equal.

Usage::

    PYTHONPATH=. python benchmarks/grid_lookup.py [--family gates --seed 0 --difficulty 0.25]
        [--points 357,1000,2000,4763,12750,51000] [--reps 240] [--plans 10]
        [--out docs/results/issue31/grid_lookup.json]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

import torch_mppi.geodesic as geodesic_module
import torch_mppi.grid as grid_module

ROOT = Path(__file__).resolve().parents[1]
_HUGE = 3.0e38  # above any grid size, finite in float32
GATHER_MIN_POINTS = 0  # set by --min-points (the plan comparison); 0 in the lookup comparison


class Trilinear:
    """Trilinear lookup in a 3-D table ``values (D, H, W)`` (layout ``(z, y, x)``) at normalised
    coordinates in ``[-1, 1]`` (clipped to the border outside), **bit for bit** what
    ``grid_sample(mode="bilinear", padding_mode="border", align_corners=True)`` returns, from
    coordinate-major input. Each step is the kernel's own float operation in its order (CPU,
    ``aten/src/ATen/native/GridSampler.cpp``): the source index ``((g + 1) / 2) * (size - 1)``
    clipped to ``[0, size - 1]`` (a NaN to ``size - 1``, as ``std::min`` does), the eight corner
    weights ``(dx * dy) * dz``, and the sum ``((0 + v_0 w_0) + v_1 w_1) + ...`` over the corners in
    the kernel's order; a corner past the last node (only at a coordinate exactly on the upper
    border, where its weight is 0) reads a zero pad node, which adds ``+0`` where the kernel adds
    nothing. The values go to one ``index_select`` of the eight corners of every point.

    The table is kept once, padded by one node per axis (:attr:`grid` is a view of it, what
    ``grid_sample`` reads). Off the CPU, and below ``GATHER_MIN_POINTS`` points (0 here), the
    lookup is ``grid_sample`` itself. Node indices are computed in the table's dtype where that is exact
    (at most ``2**24`` padded nodes in float32), in float64 otherwise.
    """

    def __init__(self, values: Tensor):
        if values.dim() != 3:
            raise ValueError(f"values must have shape (D, H, W), got {tuple(values.shape)}")
        D, H, W = values.shape
        self._padded = values.new_zeros((D + 1, H + 1, W + 1))
        self._padded[:D, :H, :W] = values
        self._shape = (D, H, W)
        self._gather = values.device.type == "cpu"
        Wp, HWp = W + 1, (H + 1) * (W + 1)
        exact = self._padded.numel() <= 2.0 / torch.finfo(values.dtype).eps  # integers exact up to 2**(mantissa+1)
        self._index_dtype = values.dtype if exact else torch.float64
        self._strides = (float(Wp), float(HWp))
        self._index_int = torch.int32 if self._padded.numel() < 2**31 else torch.int64
        corners = [0, 1, Wp, Wp + 1, HWp, HWp + 1, HWp + Wp, HWp + Wp + 1]  # the kernel's order
        self._corners = torch.tensor(corners, dtype=self._index_dtype, device=values.device).view(8, 1, 1)
        self._limit = torch.tensor([W - 1, H - 1, D - 1], dtype=values.dtype, device=values.device).view(3, 1)

    @property
    def grid(self) -> Tensor:
        """``(1, 1, D, H, W)``: the table as ``grid_sample`` reads it (a view of the padded table)."""
        D, H, W = self._shape
        return self._padded[:D, :H, :W].unsqueeze(0).unsqueeze(0)

    @property
    def nbytes(self) -> int:
        """Bytes held (the padded table)."""
        return self._padded.numel() * self._padded.element_size()

    def to(self, dtype=None, device=None) -> Trilinear:
        """The table in ``dtype`` / on ``device`` (this object if both are its own)."""
        p = self._padded
        if (dtype is None or dtype == p.dtype) and (device is None or torch.device(device) == p.device):
            return self
        D, H, W = self._shape
        return Trilinear(p[:D, :H, :W].to(dtype=dtype, device=device))

    def __call__(self, coords: Tensor, buffer=None) -> Tensor:
        """Values ``(..., N)`` at normalised coordinates ``coords (..., 3, N)`` (rows x, y, z).
        ``buffer(name, shape)``: where the large temporaries go (e.g.
        :meth:`torch_mppi.samples.Samples.buffer`: reused from one cost call to the next, so the
        lookup takes no page faults whatever the allocator does); ``None``: new tensors."""
        lead, N = coords.shape[:-2], coords.shape[-1]
        c = coords.reshape(-1, 3, N)
        L = c.shape[0]
        M = L * N
        if not self._gather or M < GATHER_MIN_POINTS:
            g = c.permute(0, 2, 1).reshape(1, 1, L, N, 3)
            out = F.grid_sample(self.grid, g, mode="bilinear", padding_mode="border", align_corners=True)
            return out.view(*lead, N)
        dt = self._padded.dtype
        new = buffer or (lambda name, shape: torch.empty(shape, dtype=dt))
        i = torch.add(c, 1.0, out=new("tri_i", (L, 3, N))).div_(2.0).mul_(self._limit)
        # the kernel's clip, min(size - 1, max(x, 0)), sends a NaN to the upper border: so does this
        i.nan_to_num_(nan=_HUGE, posinf=_HUGE, neginf=-_HUGE).clamp_min_(0.0)
        torch.minimum(i, self._limit, out=i)
        c0 = torch.floor(i, out=new("tri_c0", (L, 3, N)))
        d = new("tri_d", (2, L, 3, N))
        torch.add(c0, 1.0, out=d[0]).sub_(i)  # (x0 + 1) - x: the weight of the lower corner
        torch.sub(i, c0, out=d[1])  # x - x0: of the upper one
        wxy = torch.mul(d[:, None, :, 1], d[None, :, :, 0], out=new("tri_wxy", (2, 2, L, N)))
        w = torch.mul(wxy[None], d[:, None, None, :, 2], out=new("tri_w", (2, 2, 2, L, N)))  # (2z, 2y, 2x)
        n = c0 if self._index_dtype == dt else c0.to(self._index_dtype)
        Wp, HWp = self._strides
        base = torch.mul(n[:, 2], HWp).add_(n[:, 1], alpha=Wp).add_(n[:, 0])  # exact integers
        if self._index_dtype == dt:
            at = torch.add(base, self._corners, out=new("tri_at", (8, L, N)))
        else:
            at = torch.add(base, self._corners)
        index = self._index_buffer(new, (8 * M,))
        index.copy_(at.view(-1))  # truncation of exact non-negative integers: the node index
        p = torch.index_select(self._padded.view(-1), 0, index, out=new("tri_v", (8 * M,))).view(8, M)
        p.mul_(w.view(8, M))
        out = p[0] + 0.0  # the kernel starts from +0
        for k in range(1, 8):
            out += p[k]
        return out.view(*lead, N)

    def _index_buffer(self, new, shape) -> Tensor:
        """The node indices' buffer: a float buffer of the table's width viewed as integers."""
        if self._index_int.itemsize == self._padded.element_size():
            return new("tri_index", shape).view(self._index_int)
        return torch.empty(shape, dtype=self._index_int)


def _median_us(fn, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e6


def _points_of(planner, course, goal, n: int) -> torch.Tensor:
    """``(n, 3)`` positions along the planner's samples of one cost call (repeated or cut)."""
    p0 = torch.tensor(course.start.position, dtype=planner.dtype)
    start = torch.stack([p0, torch.tensor([0.5, 0.2, 0.0]), torch.zeros(3)])
    cost = planner.plan_cost(planner.context(start, goal))
    c = planner.config
    g = torch.Generator().manual_seed(0)
    s = torch.linspace(1.0 / c.P, 1.0, c.P).unsqueeze(1)
    W = p0 + s * (goal - p0) + torch.randn(c.N, c.P, 3, generator=g) * torch.tensor(c.sigma)
    pos = cost.samples(W).batch.pos.reshape(-1, 3)
    reps = -(-n // pos.shape[0])
    return pos.repeat(reps, 1)[:n].contiguous()


def lookups(planner, course, goal, counts, reps) -> list[dict]:
    layer = planner.esdf.layer3d
    field = planner.cost_to_go(goal)
    tables = {"esdf_3d_layer": (layer.grid, layer._scale, layer._offset)}
    if field.dims == 3:
        tables["cost_to_go"] = (field.grid, field._scale, field._offset)
    rows = []
    for name, (grid, scale, offset) in tables.items():
        tri = Trilinear(grid[0, 0])
        for n in counts:
            pts = _points_of(planner, course, goal, n)
            g = torch.addcmul(offset, pts, scale)  # (n, 3) interleaved, as grid_sample reads it
            gc = g.t().contiguous().unsqueeze(0)  # (1, 3, n), as Trilinear reads it

            def sample(grid=grid, g=g, n=n):
                return grid_module.grid_values(grid, g.view(1, n, 3)).view(-1)

            def gather(tri=tri, gc=gc):
                return tri(gc).view(-1)

            a, b = sample(), gather()
            t_s, t_g = [], []
            for _ in range(3):  # interleaved blocks
                t_s.append(_median_us(sample, reps // 3))
                t_g.append(_median_us(gather, reps // 3))
            rows.append(
                {
                    "table": name,
                    "table_shape": list(grid.shape[2:]),
                    "points": n,
                    "grid_sample_us": round(statistics.median(t_s), 1),
                    "gathers_us": round(statistics.median(t_g), 1),
                    "speedup": round(statistics.median(t_s) / statistics.median(t_g), 3),
                    "bitwise_equal": bool(torch.equal(a.view(torch.int32), b.view(torch.int32))),
                }
            )
            print(rows[-1], file=sys.stderr)
    return rows


class _Patched:
    """``torch_mppi.grid.grid_values`` (the ESDF layers' and the cost-to-go's hot-path lookup)
    sending 3-D lookups of at least ``min_points`` points to a :class:`Trilinear` of the same
    table, inside a ``with`` block of this process only."""

    def __init__(self, min_points: int):
        self.min_points, self.tables, self.original = min_points, {}, grid_module.grid_values

    def lookup(self, grid: Tensor, g: Tensor) -> Tensor:
        K, N, dim = g.shape
        if dim != 3 or K * N < self.min_points:
            return self.original(grid, g)
        tri = self.tables.get(id(grid))
        if tri is None or tri[0] is not grid:
            tri = self.tables[id(grid)] = (grid, Trilinear(grid[0, 0]))
        return tri[1](g.transpose(1, 2))

    def __enter__(self):
        grid_module.grid_values = geodesic_module.grid_values = self.lookup
        return self

    def __exit__(self, *exc):
        grid_module.grid_values = geodesic_module.grid_values = self.original


def plans(course, names, config, n_plans, min_points) -> list[dict]:
    from sim.loop.planners import make_planner

    rows = []
    goals = [torch.tensor(g, dtype=torch.float32) for g in course.goals]
    patched = _Patched(min_points)
    for name in names:
        planner = make_planner(name, course, config)
        p0 = torch.tensor(course.start.position, dtype=torch.float32)
        v0, z = torch.tensor([0.5, 0.2, 0.0]), torch.zeros(3)
        for goal in goals:
            planner.plan(p0, v0, z, goal, seed=0)  # every goal's field built before the clock

        def run(planner=planner, p0=p0, v0=v0, z=z):
            out, times = [], []
            for i in range(n_plans):
                t = time.perf_counter()
                r = planner.plan(p0, v0, z, goals[i % len(goals)], seed=i)
                times.append(time.perf_counter() - t)
                out.append(torch.cat([r.waypoints.reshape(-1), r.coefficients.reshape(-1)]))
            return statistics.median(times) * 1e3, out

        on, off, same = [], [], True
        for _ in range(3):  # interleaved
            t_off, a = run()
            with patched:
                t_on, b = run()
            off.append(t_off)
            on.append(t_on)
            same = same and all(torch.equal(x, y) for x, y in zip(a, b))
        rows.append(
            {
                "planner": name,
                "plans": n_plans,
                "grid_sample_ms": round(statistics.median(off), 2),
                "gathers_ms": round(statistics.median(on), 2),
                "speedup": round(statistics.median(off) / statistics.median(on), 3),
                "plans_bitwise_equal": bool(same),
            }
        )
        print(rows[-1], file=sys.stderr)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="gates")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--difficulty", type=float, default=0.25)
    ap.add_argument("--points", default="357,1000,2000,4763,12750,51000")
    ap.add_argument("--reps", type=int, default=240)
    ap.add_argument("--planners", default="risk,no-risk,vmax-linear")
    ap.add_argument("--plans", type=int, default=10)
    ap.add_argument("--min-points", type=int, default=8192, help="the fewest points a plan's lookup gathers")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "issue31" / "grid_lookup.json"))
    args = ap.parse_args(argv)

    from _machine import machine_info  # the sibling script (benchmarks/ is on sys.path)

    from risk_models.files import write_json_atomic
    from sim.courses.generate import generate_course
    from sim.loop.planners import make_planner
    from sim.vehicle import load_vehicle
    from torch_mppi import tune_allocator
    from torch_mppi.planner import PlannerConfig

    torch.set_num_threads(1)
    tuned = tune_allocator()  # as the CLI does (torch_mppi.allocator)
    course = generate_course(args.family, args.seed, args.difficulty)
    config = PlannerConfig.fast().for_vehicle(load_vehicle("crazyflie2"))
    probe = make_planner("no-risk", course, config)
    if probe.esdf.layer3d is None:
        raise SystemExit(f"course {course.name} has no 3-D ESDF layer: pick a gates course")
    goal = torch.tensor(course.goals[0], dtype=torch.float32)
    doc = {
        "command": "PYTHONPATH=. python benchmarks/grid_lookup.py " + " ".join(argv or sys.argv[1:]),
        "machine": machine_info(),
        "allocator_tuned": tuned,
        "course": course.name,
        "lookup": lookups(probe, course, goal, [int(x) for x in args.points.split(",")], args.reps),
        "plan_min_points": args.min_points,
        "plan": plans(course, [n for n in args.planners.split(",") if n], config, args.plans, args.min_points),
    }
    write_json_atomic(args.out, doc)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
