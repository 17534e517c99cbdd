"""`ns-localize`: build landmarks, localize queries, evaluate poses, run the demo."""

from __future__ import annotations

import tyro


def entrypoint() -> None:
    tyro.cli(lambda: None, description=__doc__)


if __name__ == "__main__":
    entrypoint()
