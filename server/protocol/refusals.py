"""A refused operator action. Its code travels on the wire (OperatorReply.error is
"<code>: <explanation>", docs/protocol.md): scripts branch on the code, people read the message."""

from __future__ import annotations


class ControlError(Exception):
    """A refused operator action; `code` is stable for scripts, the message is for people."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
