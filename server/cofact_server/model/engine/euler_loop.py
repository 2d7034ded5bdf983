"""The Euler loop over a batch's factual and counterfactual rows, free of host synchronisation.

Everything data-dependent is decided once per batch, on the host, into a RowPlan of index tensors:
which row's state each row follows, which row holds each row's v_uncond, each row's mode and gamma.
The loop itself is the same kernels at every step and for every mix of modes (gathers with those
indices and guidance picked by torch.where), on a row count padded to a bucket, so it can be
captured as one CUDA graph per bucket or compiled once per bucket.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext, suppress
from dataclasses import dataclass

import torch

from cofact_server.model.engine.expert_step import ExpertStep, StaticPrefixCache, StepConditioning
from cofact_server.model.engine.options import EngineOptions
from cofact_server.model.engine.rtc import RTCGuide
from cofact_server.model.method import guidance
from cofact_server.model.params import MODE_CODES, CofactParams

log = logging.getLogger(__name__)

@dataclass
class RowPlan:
    """How B requests map onto the loop's rows: 0..B-1 factual, then one counterfactual row per request with an
    action-level mode, then padding up to `padded_rows`. Index tensors are [padded_rows], on the device."""

    requests: int
    cf_of: list[int]  # requests with a counterfactual prefix row (action-level mode or CCR), in prefix order
    keep: list[int]  # prefix cache rows the loop runs on: the factual rows, then the guided counterfactual rows
    padded_rows: int
    source: torch.Tensor  # the row whose state each row takes after a step (a counterfactual row: its request's)
    uncond: torch.Tensor  # the row whose velocity is each row's v_uncond (itself when unguided)
    modes: torch.Tensor
    gammas: torch.Tensor
    keep_rows: torch.Tensor | None  # `keep` on the device, None when it is every prefix row

    @property
    def rows(self) -> int:
        return len(self.keep)


def loop_rows(params: CofactParams) -> int:
    """The loop rows a request takes: its factual row, and its counterfactual row when it guides its actions."""
    return 1 + params.guides_actions


def bucket_sized_parts(params: Sequence[CofactParams], largest: int) -> list[slice]:
    """Consecutive parts of a batch whose loop rows each fit in `largest` rows (one part when the batch does)."""
    parts, start, rows = [], 0, 0
    for i, p in enumerate(params):
        if rows + loop_rows(p) > largest and i > start:
            parts.append(slice(start, i))
            start, rows = i, 0
        rows += loop_rows(p)
    return [*parts, slice(start, len(params))]


def plan_rows(params: Sequence[CofactParams], options: EngineOptions, device: torch.device,
              to_device: Callable[[torch.Tensor], torch.Tensor] | None = None) -> RowPlan:
    """The batch's RowPlan; its index tensors are copied to `device` by `to_device` when given (the preparation's
    pinned, non-blocking copies)."""
    to_device = to_device or (lambda t: t.to(device))
    b = len(params)
    cf_of = [i for i, p in enumerate(params) if p.needs_counterfactual]
    guided = [i for i in cf_of if params[i].guides_actions]
    keep = list(range(b)) + [b + cf_of.index(i) for i in guided]
    padded = options.bucket(len(keep))
    source = list(range(padded))
    uncond = list(range(padded))
    modes = [MODE_CODES["none"]] * padded
    gammas = [0.0] * padded
    for j, i in enumerate(guided):
        source[b + j], uncond[i] = i, b + j
    for i, p in enumerate(params):
        modes[i], gammas[i] = MODE_CODES[p.mode], float(p.gamma)
    index = to_device(torch.tensor([source, uncond, modes], dtype=torch.long))
    keep_rows = None if len(keep) == b + len(cf_of) else to_device(torch.tensor(keep, dtype=torch.long))
    return RowPlan(b, cf_of, keep, padded, index[0], index[1], index[2],
                   to_device(torch.tensor(gammas, dtype=torch.float32)), keep_rows)


def euler_loop(velocity, x: torch.Tensor, conditioning: Sequence[StepConditioning], static: StaticPrefixCache,
               source: torch.Tensor, uncond: torch.Tensor, modes: torch.Tensor, gammas: torch.Tensor,
               action_dim: int, rtc: RTCGuide | None = None, rtc_first: bool = False) -> torch.Tensor:
    """lerobot's Euler integration (x <- x + dt v, t from 1 to 0) of every row at once; x [R, L, A] is the noise.

    RTC (rtc.py) corrects, by default, the velocity a request integrates, after OPG/CFG: the pull toward the
    previous chunk is then not scaled or projected away by the guidance, and the seam stays continuous.
    `rtc_first` corrects v_cond before the guidance instead (on the reach world it keeps OPG's success but
    smooths the seams far less; README, "Real-time chunking")."""
    dt = -1.0 / len(conditioning)
    x = x.index_select(0, source)
    for k, step in enumerate(conditioning):
        v = velocity(x, step, static)
        if rtc is not None and rtc_first:  # --rtc-order before-guidance: on the factual rows' v_cond
            v = rtc(x, v, 1.0 + k * dt)
        v = guidance.guided_velocity(v, v.index_select(0, uncond), modes, gammas, action_dim)
        if rtc is not None and not rtc_first:
            v = rtc(x, v, 1.0 + k * dt)
        x = (x + dt * v).index_select(0, source)
    return x


class EulerRunner:
    """Runs the loop for a batch: eager, with the expert step compiled, or replayed from a CUDA graph per bucket.

    A shape (row bucket, prefix length) is captured, or compiled, on its first batch (the server's warm-up runs one
    per row bucket and prompt bucket before it serves), holding `device_lock` (the engine's preparation lock, so no
    other thread of the engine issues device work meanwhile). Every graph allocates from one shared memory pool. A
    shape whose capture fails runs eagerly for the rest of the process, each such shape said in the log.

    Once `serving` is set (after the warm-up), a shape met for the first time is counted in `after_ready` ("shape",
    and "compile" / "capture" when it compiles or captures while serving), logged, and passed to `on_after_ready`."""

    def __init__(self, expert: ExpertStep, action_dim: int, options: EngineOptions,
                 device_lock: AbstractContextManager | None = None,
                 capture: Callable[..., CapturedEulerLoop] | None = None):
        self.expert, self.action_dim, self.options = expert, action_dim, options
        self.velocity = torch.compile(expert.velocity, dynamic=False) if options.compile else expert.velocity
        # per (row bucket, prefix length), reused batch after batch: the compact prefix's length varies with the
        # batch's cameras and prompt bucket, and a length coming back finds its buffers (and its graph) again
        self._static: dict[tuple[int, int], StaticPrefixCache] = {}
        self._graphs: dict[tuple[int, int], CapturedEulerLoop] = {}
        self._device_lock = device_lock if device_lock is not None else nullcontext()
        self._capture = capture or CapturedEulerLoop
        self.eager_shapes: set[tuple[int, int]] = set()  # (row bucket, prefix length) whose capture failed
        self._met: set[tuple[int, int]] = set()
        self.serving = False
        self.after_ready: Counter[str] = Counter()
        self.on_after_ready: Callable[[str], None] | None = None
        self._pool = None  # torch.cuda.graph_pool_handle(), made on the first capture

    @property
    def shapes(self) -> list[tuple[int, int]]:
        """The (row bucket, prefix length) shapes met so far, in order."""
        return sorted(self._met)

    def _first_meeting(self, key: tuple[int, int], rtc: bool) -> None:
        if key in self._met:
            return
        self._met.add(key)
        if not self.serving:
            return
        kinds = ["shape"] + ["compile"] * self.options.compile
        kinds += ["capture"] * (self.options.cuda_graphs and not rtc and key not in self.eager_shapes)
        for kind in kinds:
            self.after_ready[kind] += 1
            if self.on_after_ready is not None:
                self.on_after_ready(kind)
        made = " and ".join(k for k in kinds if k != "shape")
        (log.warning if made else log.info)(
            "first batch of %d rows x %d prefix tokens after ready%s", *key,
            f": {made} while serving (the warm-up did not cover this shape)" if made else "")

    def static_for(self, rows: int, prefix_len: int, device: torch.device) -> StaticPrefixCache:
        static = self._static.get((rows, prefix_len))
        if static is None:
            static = self._static[rows, prefix_len] = self.expert.allocate(rows, prefix_len, device)
        return static

    @torch.no_grad()
    def run(self, cache, pad_masks: torch.Tensor, noise: torch.Tensor, plan: RowPlan,
            rtc: RTCGuide | None = None) -> torch.Tensor:
        """Actions [B, L, A] from the filled backbone cache (rows B + len(cf_of)), its pad masks and the noise [B].
        A batch with RTC rows runs eagerly (RTC's per-step work is host-driven, not capturable)."""
        cache_rows = cache
        if plan.keep_rows is not None:  # counterfactual rows only CCR needed are left out of the loop
            cache_rows, pad_masks = _select(cache, plan.keep_rows), pad_masks.index_select(0, plan.keep_rows)
        static = self.static_for(plan.padded_rows, pad_masks.shape[1], pad_masks.device)
        self._first_meeting((plan.padded_rows, static.prefix_len), rtc is not None)
        self.expert.fill(static, cache_rows, pad_masks)
        x0 = torch.zeros((plan.padded_rows, *noise.shape[1:]), dtype=noise.dtype, device=noise.device)
        x0[:plan.requests] = noise
        if rtc is not None:
            return self.loop(static, x0, plan.source, plan.uncond, plan.modes, plan.gammas, rtc)[:plan.requests]
        key = (plan.padded_rows, static.prefix_len)
        if self.options.cuda_graphs and key not in self.eager_shapes:
            graph = self._graphs.get(key)
            if graph is None or graph.static is not static:  # captured on this shape's buffers only
                graph = self._captured(key, static, x0, plan)
            if graph is not None:
                return graph.replay(x0, plan)[:plan.requests].clone()
        return self.loop(static, x0, plan.source, plan.uncond, plan.modes, plan.gammas)[:plan.requests]

    def _captured(self, key: tuple[int, int], static: StaticPrefixCache, x0: torch.Tensor,
                  plan: RowPlan) -> CapturedEulerLoop | None:
        with self._device_lock:
            try:
                if self._pool is None and self.options.cuda_graphs and x0.is_cuda:
                    self._pool = torch.cuda.graph_pool_handle()
                graph = self._graphs[key] = self._capture(self, static, x0, plan, pool=self._pool)
                return graph
            except Exception as exc:  # noqa: BLE001  (a shape that cannot be captured still runs, eagerly)
                log.warning("CUDA graph capture failed for %d rows x %d prefix tokens (%s: %s); CUDA graphs are off "
                            "for that shape for the rest of the process: it runs eagerly", *key, type(exc).__name__,
                            " ".join(str(exc).split()))
                self.eager_shapes.add(key)
                self._graphs.pop(key, None)
                return None

    def loop(self, static, x0, source, uncond, modes, gammas, rtc: RTCGuide | None = None) -> torch.Tensor:
        return euler_loop(self.velocity, x0, self.expert.conditioning(), static, source, uncond, modes, gammas,
                          self.action_dim, rtc, self.options.rtc_order == "before-guidance")


def _select(cache, rows: torch.Tensor):
    """The cache's layers' (K, V) at some rows, as objects with .keys/.values (what ExpertStep.fill reads)."""
    return _Rows([_KV(layer.keys.index_select(0, rows), layer.values.index_select(0, rows)) for layer in cache.layers])


@dataclass
class _KV:
    keys: torch.Tensor
    values: torch.Tensor


@dataclass
class _Rows:
    layers: list[_KV]


class CapturedEulerLoop:
    """The whole Euler loop of one bucket as a CUDA graph. Its inputs are the bucket's static prefix cache (filled in
    place before each replay), the noise and the plan's index tensors, copied into the graph's own tensors.

    `pool`: the memory pool every graph of the runner allocates from (one pool, not one per graph). Sharing it is safe
    here because replays are never concurrent (one stream, one model thread) and each replay's output is cloned
    before any other graph replays; every input a graph reads is allocated outside the pool."""

    def __init__(self, runner: EulerRunner, static: StaticPrefixCache, x0: torch.Tensor, plan: RowPlan,
                 pool=None):
        self.static = static
        self.x0 = x0.clone()
        self.index = [t.clone() for t in (plan.source, plan.uncond, plan.modes, plan.gammas)]
        runner.expert.conditioning()  # computed before capture: the graph reads it, never builds it

        def run() -> torch.Tensor:
            return runner.loop(static, self.x0, *self.index)

        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up outside the graph (allocator pools, lazy kernel init)
            for _ in range(2):
                run()
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        stream = torch.cuda.current_stream()
        try:  # thread_local: another thread's allocations (cudaMalloc after the capture emptied the cache) stay legal
            with torch.cuda.graph(self.graph, pool=pool, capture_error_mode="thread_local"):
                self.out = run()
        except Exception:
            with suppress(Exception):  # give back what the failed capture holds, so the allocator can recycle it
                self.graph.reset()
            raise
        finally:
            # a failed capture_end leaves torch.cuda.graph's capture stream current, and later work there would not
            # wait for what is queued on this one
            torch.cuda.set_stream(stream)

    def replay(self, x0: torch.Tensor, plan: RowPlan) -> torch.Tensor:
        self.x0.copy_(x0)
        for mine, given in zip(self.index, (plan.source, plan.uncond, plan.modes, plan.gammas)):
            mine.copy_(given)
        self.graph.replay()
        return self.out
