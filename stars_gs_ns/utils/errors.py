"""Errors about the user's data (COLMAP models, images, partitions, meshes), raised by every stage.

Every message is a single line that says what is wrong and how to fix it, so it reads well both
in a terminal (``ns-train`` prints the exception) and in logs / test assertions.
"""

from __future__ import annotations


class StarsDataError(ValueError):
    """A dataset problem the user can fix (missing folder, empty model, too strict filter, ...).

    Subclasses ``ValueError`` so callers that already catch nerfstudio's ``ValueError``s keep working.
    Line breaks in the message are folded into single spaces to keep it on one line.
    """

    def __init__(self, message: str):
        super().__init__(" ".join(part.strip() for part in str(message).splitlines() if part.strip()))
