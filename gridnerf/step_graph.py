"""A training step's device work captured as one CUDA graph and replayed (train.cuda_graph).

StepGraph knows nothing of the trainer: it is given the step as a callable (`device_step(n_rays) ->
(rays_o, rays_d, RenderOutput, loss)`) and the few things a capture must watch (see `GraphedStep`).

A graph replay launches the step's ~140 kernels at once (session 3's H100 step was launch-bound: 10 ms of
host time for 4 ms of GPU work; since launches are recorded, the graph gains 5-12% on lego, session 6).
A graph freezes shapes and addresses, so:
- the ray count and the sample buffer are fixed at capture (the budget's plan, with headroom). A graph
  replays while the plan stays near its ray count (graph_fits_plan: up to RAY_GROWTH x more rays planned,
  and as long as its buffer holds the samples its rays are expected to need); otherwise it is dropped, the
  eager step adapts and a later step captures at the new plan. The plan moves most while the occupancy
  grid prunes early on, so a few captures per run are normal; the trainer counts the rays a step really
  ran (its batch's length), not the plan's;
- the grid and the optimiser are read by address: upsampling replaces them, so the graph is dropped;
- the occupancy bitfield is replaced by every update: it is copied into the captured buffer before a
  replay (a tightened box changes its shape and drops the graph);
- learning rates live in device tensors (updated in place), and so does the step index the non-finite
  guard records;
- the trainer's generator is registered with the graph, so each replay draws fresh rays;
- every eager step runs on the capture stream too (_eager: autograd's per-parameter nodes outlive a step).
The eager step stays the reference: tests/test_step_graph.py compares the two on CUDA.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

GRAPH_HEADROOM = 1.25   # sample buffer of a captured step, over the capacity the budget planned
RAY_GROWTH = 1.3        # recapture once the plan allows this many times the captured graph's rays
MAX_CAPTURES = 24       # past this many captures in one run, stay eager (the plan keeps moving)
EAGER_BEFORE_CAPTURE = 2  # eager steps after a change: the optimiser's state must exist before capture


def graph_fits_plan(graph_rays: int, graph_capacity: int, n_rays: int, capacity: int) -> bool:
    """Whether a graph captured with graph_rays rays and a graph_capacity sample buffer may run a step the
    budget planned as n_rays rays in a buffer of `capacity` samples (sized for n_rays with headroom): its own
    rays need about capacity * graph_rays / n_rays of buffer, and a plan past RAY_GROWTH x its rays is worth
    a new capture (a bigger batch)."""
    if n_rays <= 0 or n_rays > RAY_GROWTH * graph_rays:
        return False
    return capacity * graph_rays <= graph_capacity * n_rays


def unsupported_reason(enabled: bool, device: torch.device, has_estimator: bool,
                       reduces_gradients: bool) -> str | None:
    """Why a step cannot be replayed as a graph (None: it can)."""
    if not enabled:
        return "train.cuda_graph is off"
    if device.type != "cuda":
        return "not on CUDA"
    if not has_estimator:
        return "uniform marching sizes its sample buffer on the host"
    if reduces_gradients:
        return "data-parallel gradient reduction"
    if not hasattr(torch.cuda.CUDAGraph, "register_generator_state"):
        return "this torch cannot register a generator with a graph"
    return None


@dataclass
class GraphedStep:
    """What a StepGraph replays and watches. device_step(n_rays) runs one step's device work; refs() lists
    what the graph reads by address that Python may rebind (grid, optimiser, learning rates...); ready()
    says whether a capture may happen now (e.g. past the occupancy warm-up); estimator and budget are the
    occupancy grid (its bitfield, capacity and demand) and the sample budget (granule, max_samples)."""
    device_step: Callable[[int], tuple]
    refs: Callable[[], tuple]
    ready: Callable[[], bool]
    estimator: object
    budget: object
    generator: torch.Generator
    device: torch.device


class StepGraph:
    """step(n_rays, capacity) -> (rays_o, rays_d, RenderOutput, loss) of one training step, replayed from
    a CUDA graph when the captured one still fits, else run eagerly (capturing when it may). A replay runs
    the graph's own ray count, which may differ from n_rays: rays_o's length is the step's."""

    def __init__(self, spec: GraphedStep):
        self.spec = spec
        self.graph = None
        self.static = None
        self.rays = self.capacity = 0
        self.captures = 0
        self.replays = 0
        self.eager_steps = 0
        self.failure: str | None = None
        self._refs: tuple = ()
        self._bitfield = None
        self._demand = None
        self._stream = None  # warm-up and capture stream (one, kept: Warp's stream cache knows it)

    def _current_refs(self) -> tuple:
        est = self.spec.estimator
        return (est.levels, est.aabb, *self.spec.refs())

    def _fits(self, n_rays: int, capacity: int) -> bool:
        refs = self._current_refs()
        return (graph_fits_plan(self.rays, self.capacity, n_rays, capacity) and len(refs) == len(self._refs)
                and all(a is b for a, b in zip(refs, self._refs))
                and self.spec.estimator.bitfield.shape == self._bitfield.shape)

    def drop(self) -> None:
        self.graph = self.static = self._bitfield = self._demand = None
        self._refs = ()
        self.eager_steps = 0

    def _may_capture(self, n_rays: int) -> bool:
        return (self.failure is None and self.captures < MAX_CAPTURES and self.eager_steps >= EAGER_BEFORE_CAPTURE
                and self.spec.ready())

    def step(self, n_rays: int, capacity: int):
        if self.graph is not None and not self._fits(n_rays, capacity):
            self.drop()
        if self.graph is None:
            if self._may_capture(n_rays):
                return self._capture(n_rays, capacity)
            self.eager_steps += 1
            return self._eager(n_rays)
        est = self.spec.estimator
        if est.bitfield is not self._bitfield:  # an occupancy update built a new one
            self._bitfield.copy_(est.bitfield)
            est.bitfield = self._bitfield
        est.capacity = self.capacity
        self.graph.replay()
        self.replays += 1
        o, d, out, loss = self.static
        est.demand = self._demand
        return o, d, out, loss.clone()

    def _eager(self, n_rays: int):
        """One eager device step on the capture stream. Autograd keeps each parameter's AccumulateGrad node
        alive across steps, tied to the stream it was made on; one made on the legacy default stream makes
        the captured backward sync with that stream, which a capture refuses ("operation would make the
        legacy stream depend on a capturing blocking stream", the failure of the first H100 runs)."""
        spec = self.spec
        main = torch.cuda.current_stream(spec.device)
        if self._stream is None:
            self._stream = torch.cuda.Stream(spec.device)
        side = self._stream
        side.wait_stream(main)
        with torch.cuda.stream(side):
            result = spec.device_step(n_rays)
        main.wait_stream(side)
        o, d, out, loss = result
        for x in (o, d, out.rgb, out.opacity, out.depth, out.samples_per_ray, loss, spec.estimator.demand):
            x.record_stream(main)  # side-stream blocks, read on the main stream from here on
        return result

    def _capture(self, n_rays: int, capacity: int):
        """One eager step on a side stream (a real step, and the capture's warm-up), then record the next."""
        spec = self.spec
        est = spec.estimator
        granule = spec.budget.granule
        cap = int(min(spec.budget.max_samples, granule * math.ceil(GRAPH_HEADROOM * capacity / granule)))
        est.capacity = cap
        result = self._eager(n_rays)  # also the capture's warm-up, on the stream it is captured on
        main, side = torch.cuda.current_stream(spec.device), self._stream
        eager_demand = est.demand
        self.captures += 1
        graph = torch.cuda.CUDAGraph()
        try:
            graph.register_generator_state(spec.generator)
            # the outer context restores the main stream even when capture_end raises (torch.cuda.graph's
            # __exit__ then skips its own stream restore)
            with torch.cuda.stream(main), torch.cuda.graph(graph, stream=side):
                static = spec.device_step(n_rays)
        except Exception as err:  # noqa: BLE001 (any capture failure: train on eagerly, say why once)
            self.failure = failure_chain(err)
            self.drop()
            est.demand = eager_demand  # not the failed capture's (never computed) count
            release_generators(spec.generator, spec.device)
            torch.cuda.synchronize(spec.device)
            return result
        self.graph, self.static = graph, static
        self.rays, self.capacity = n_rays, cap
        # the capture only recorded: its demand is filled by the first replay. This step's budget record
        # (and the progress counter) must read the eager step's count.
        self._demand, est.demand = est.demand, eager_demand
        self._bitfield = est.bitfield
        self._refs = self._current_refs()
        return result

    def summary(self) -> dict:
        return {"captures": self.captures, "replays": self.replays, "failure": self.failure,
                "rays": self.rays, "capacity": self.capacity}


def failure_chain(err: BaseException) -> str:
    """One line per exception of err's chain, the first cause first: torch.cuda.graph's exit calls
    capture_end even when the captured code raised, and its "capture invalidated" error then hides the
    error that invalidated the capture (kept as its __context__)."""
    chain, seen = [], set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        text = str(err).strip().splitlines()
        chain.append(f"{type(err).__name__}: {text[0] if text else ''}")
        err = err.__cause__ or err.__context__
    return " | then ".join(reversed(chain))


def release_generators(generator: torch.Generator, device: torch.device) -> None:
    """After a failed capture: torch puts the generators registered with a graph (the trainer's, and the
    device's default one, which every capture registers) back out of capture mode only when capture_end
    succeeds, and every later random draw on them raises "Offset increment outside graph capture". A
    fresh copy of each one's state (seed and offset kept, not capturing) lets training go on eagerly."""
    index = device.index if device.index is not None else torch.cuda.current_device()
    for gen in (generator, torch.cuda.default_generators[index]):
        gen.graphsafe_set_state(gen.clone_state())
