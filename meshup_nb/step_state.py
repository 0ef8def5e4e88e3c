"""What one Deformer step changes and measures, at its boundaries: the snapshot that undoes a step
which fails half-way, the clock of its phases, and Ctrl-C deferred to the next step boundary."""
from __future__ import annotations

import contextlib
import signal
import threading
import time
import warnings

import torch

__all__ = ["PHASES", "PhaseClock", "StepSnapshot", "deferred_sigint", "run_steps", "step_record"]

# Where a step's seconds go (``history[i]["phases"]``): the forward solve, rendering, localisation
# (capture targets, its own UNet passes, masks and accumulation), the guidance call (model input
# preparation and the UNet branches), the backward pass (through the renderer and the solve into
# J), and the rest (Adam, the regulariser).
PHASES = ("solve", "render", "roi", "unet", "backward", "other")


class PhaseClock:
    """Adds the seconds since the last lap to ``phases[name]``."""

    def __init__(self, phases: dict[str, float]):
        self.phases, self.last = phases, time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.phases[name] += now - self.last
        self.last = now


class StepSnapshot:
    """Copies of everything a step of ``deformer`` changes: the parameters (J, or a field's control
    sets), Adam's moments (clones, one per parameter entry), the run's generators and torch's
    global ones, the weight schedule, V_R, the step count and the history's length. ``restore``
    puts them back into the same objects."""

    def __init__(self, deformer):
        d = deformer
        self.params = [p.detach().clone() for p in d.param.parameters()]
        self.adam = {p: {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in state.items()}
                     for p, state in d.optimizer.state.items()}
        self.rngs = d.rngs.state_dict()
        self.torch_rng = torch.get_rng_state()
        self.cuda_rng = torch.cuda.get_rng_state(d.device) if d.device.type == "cuda" else None
        self.roi = d.localizer.state_dict()
        self.schedule = d.schedule.state_dict()
        self.step, self.history = d.step_count, len(d.history)

    def restore(self, deformer) -> None:
        d = deformer
        with torch.no_grad():
            for p, saved in zip(d.param.parameters(), self.params):
                p.copy_(saved)
                p.grad = None
        d.optimizer.state.clear()
        d.optimizer.state.update(self.adam)
        d.rngs.load_state_dict(self.rngs)
        torch.set_rng_state(self.torch_rng)
        if self.cuda_rng is not None:
            torch.cuda.set_rng_state(self.cuda_rng, d.device)
        d.schedule.load_state_dict(self.schedule)  # after the generators: its own is one of them
        d.localizer.load_state_dict(self.roi)
        d.step_count = self.step
        del d.history[self.history:]


def step_record(step: int, passes: list[dict], reg: float, reg_weight: float, t0: float,
                phases: dict[str, float], weights: list[float]) -> dict:
    """The history record of step ``step`` that began at ``t0`` (perf_counter) at blend ``weights``,
    from its passes' diagnostics; the seconds no phase claimed go to ``phases["other"]``."""
    sds = sum(p["sds"] for p in passes) / len(passes)
    ts = [p["t"] for p in passes]
    seconds = time.perf_counter() - t0
    phases["other"] = max(0.0, seconds - sum(phases.values()))
    return dict(step=step, loss=sds + reg_weight * reg, sds=sds, reg=reg, t=ts[0] if len(ts) == 1 else ts,
                grad_norm=max(p["grad_norm"] for p in passes), masked=passes[0]["masked"], seconds=seconds,
                phases=phases, weights=list(weights))


def run_steps(deformer, target: int, callbacks, progress: bool) -> None:
    """``Deformer.run``'s loop: step ``deformer`` up to step ``target``, checkpointing every
    ``config.checkpoint_every`` steps, until a callback returns False or ``stop()``; a Ctrl-C
    ends it at the next step boundary (or, a second one, at once: the step undoes itself), saves
    and warns instead of raising."""
    from tqdm.auto import tqdm

    d, path = deformer, deformer.checkpoint_path
    d.stop_requested, d.interrupted = False, False
    start = d.step_count
    bar = tqdm(total=target, initial=d.step_count, desc="MeshUp", disable=not progress, leave=True)
    in_step = False  # an interrupt inside a step: the step undid itself
    with deferred_sigint() as pending:
        try:
            while d.step_count < target and not d.stop_requested:
                in_step = True
                record = d.step()
                in_step = False
                bar.update(1)
                bar.set_postfix(loss=f"{record['loss']:.4g}", t=record["t"])
                if path and d.step_count % d.config.checkpoint_every == 0:
                    d.save_checkpoint(path)
                if pending():
                    raise KeyboardInterrupt
                if any(cb(d, record) is False for cb in callbacks):
                    break
        except KeyboardInterrupt:
            d.interrupted = True
            if path:
                d.save_checkpoint(path)
            where = (f"during step {d.step_count + 1}, which was undone: state at step {d.step_count}"
                     if in_step else f"at step {d.step_count}")
            message = (f"interrupted {where}" + (f"; state saved to {path}" if path else "")
                       + "; call run() again to continue")
            warnings.warn(message, RuntimeWarning, stacklevel=3)  # at the caller of Deformer.run
        finally:
            bar.close()
    # a resumed run that was already finished has nothing new to save
    if path and not d.interrupted and d.step_count > start:
        d.save_checkpoint(path)


@contextlib.contextmanager
def deferred_sigint():
    """While active (main thread only), the first SIGINT only sets a flag the run loop checks at the
    next step boundary; a second one raises KeyboardInterrupt at once. Yields ``pending()``."""
    hits = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return

    def handler(signum, frame):
        hits.append(signum)
        if len(hits) > 1:
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: bool(hits)
    finally:
        signal.signal(signal.SIGINT, previous)
