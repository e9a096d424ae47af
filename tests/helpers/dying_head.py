"""An action head that SIGKILLs its own process once, at its ``at``-th call, in any process but ``driver``
(a Ray actor), so that a test can kill a worker in the middle of an evaluation episode. Imported by path:
``tests.helpers.dying_head:head`` (the weights are the built-in head's)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from di2_trl.modules.head import ActionHead


class DyingHead(ActionHead):
    def __init__(self, cfg, marker: str, driver: int, at: int) -> None:  # noqa: ANN001 - a ModelConfig
        from di2_trl.policies import head_in_dim

        super().__init__(cfg.head, head_in_dim(cfg))
        self.marker, self.driver, self.at, self.calls = marker, driver, at, 0

    def _tick(self) -> None:
        self.calls += 1
        if os.getpid() != self.driver and self.calls == self.at and not os.path.exists(self.marker):
            Path(self.marker).write_text(str(os.getpid()))  # written first: the rerun's actors live
            os.kill(os.getpid(), signal.SIGKILL)

    def forward(self, x, mask=None):  # noqa: ANN001, ANN201
        self._tick()
        return super().forward(x, mask)

    def last(self, window, n):  # noqa: ANN001, ANN201 - the deployed policy's call, one per env step
        self._tick()
        return super().last(window, n)


def head(cfg, marker: str, driver: int, at: int = 4) -> DyingHead:  # noqa: ANN001
    return DyingHead(cfg, marker, driver, at)
