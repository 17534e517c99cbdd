"""The `ulfloc` trainer: nerfstudio's Trainer, whose event writers get the per-step scalars at logging
steps, and whose model computes its training metrics at those steps only.

At every step nerfstudio's loop stores the iteration time and the rays per second (running means over
the last `max_buffer_size` steps), the ETA and each scheduled learning rate, and writes its store out:
`--vis tensorboard` serialised four protobuf records a step on the training thread (pure-Python
protobuf: nerfstudio pins protobuf <= 3.20.3), and wandb and comet send them. Those scalars now reach
the event writers at nerfstudio's logging steps (every `steps_per_log`), where the losses are written:
4.6 records a step -> 1.0 (docs/benchmarks.md, session 36). The console table and the viewer read
nerfstudio's running means, not the writers, and are unchanged. The training metrics (PSNR), which the
loop writes only at logging steps, were computed at every step; the model now gets `log_metrics` first.
"""

from __future__ import annotations

from typing import Literal

from nerfstudio.engine.trainer import Trainer
from nerfstudio.utils import writer
from nerfstudio.utils.misc import step_check

_PER_STEP = frozenset(e.value for e in (writer.EventName.ITER_TRAIN_TIME, writer.EventName.TRAIN_RAYS_PER_SEC,
                                        writer.EventName.ETA))


def _per_step(name: str) -> bool:
    """A scalar nerfstudio's loop stores at every step (`Optimizers.scheduler_step_all`: learning_rate/*)."""
    return name in _PER_STEP or name.startswith("learning_rate/")


def scalars_at_log_steps(event_writer: writer.Writer, steps_per_log: int) -> None:
    """Makes `event_writer` skip the per-step scalars at steps that are not logging steps (multiples of
    `steps_per_log`, by nerfstudio's `step_check`). The writer keeps its class (`training` looks for
    TensorboardWriter to close it); a second call changes nothing."""
    inner = event_writer.write_scalar
    if getattr(inner, "at_log_steps", False):
        return

    def write_scalar(name: str, scalar, step: int) -> None:
        if step_check(step, steps_per_log, run_at_zero=True) or not _per_step(name):
            inner(name, scalar, step)

    write_scalar.at_log_steps = True  # type: ignore[attr-defined]
    event_writer.write_scalar = write_scalar  # type: ignore[method-assign]


class UlflocTrainer(Trainer):
    """nerfstudio's Trainer; see the module docstring."""

    def setup(self, test_mode: Literal["test", "val", "inference"] = "val") -> None:
        super().setup(test_mode)
        for w in writer.EVENT_WRITERS:
            if not isinstance(w, writer.LocalWriter):
                scalars_at_log_steps(w, self.config.logging.steps_per_log)

    def _after_train(self) -> None:
        """nerfstudio's end of training (the last checkpoint and events), then tensorboard's file flushed:
        its writer thread could still hold queued records (the total training time) when `train()`
        returned, missing from the file until the process ended."""
        super()._after_train()
        for w in writer.EVENT_WRITERS:
            if isinstance(w, writer.TensorboardWriter):
                w.tb_writer.flush()

    def train_iteration(self, step: int):
        """nerfstudio's iteration, the model told first whether this step's metrics are logged."""
        self.pipeline.model.log_metrics = step_check(step, self.config.logging.steps_per_log, run_at_zero=True)
        return super().train_iteration(step)
