"""Child processes started as a user starts them."""

from __future__ import annotations

import signal
import subprocess


def popen_as_from_a_terminal(cmd: list[str], **kwargs) -> subprocess.Popen:
    """`subprocess.Popen(cmd, **kwargs)` with SIGINT at its default in the child, as a terminal starts a command.

    A background job of a shell without job control (`cmd &` in a script; a CI run here was started with
    `nohup .ci/run &`) inherits SIGINT ignored, an ignored signal stays ignored across exec, and Python then
    installs no KeyboardInterrupt handler: a Ctrl-C test would see the command finish with exit 0 (it did, for
    `contactart run` and for the Ray driver). A caught signal is reset to its default at exec, so a Python
    handler in place for the moment of the fork gives the child SIG_DFL (no preexec_fn: the test process has
    threads)."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen(cmd, **kwargs)
    finally:
        signal.signal(signal.SIGINT, before)
