"""Logging set-up of the daemon and its device worker: one line per event on stderr, with
syslog priority prefixes when stderr is the journal."""

from __future__ import annotations

import logging
import os
import sys


class _JournalFormatter(logging.Formatter):
    """``<N>`` syslog priority prefixes for journald; own timestamps only off the journal."""

    PRIORITIES = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
                  logging.CRITICAL: 2}

    def __init__(self, journal: bool):
        super().__init__("%(name)s: %(message)s" if journal else
                         "%(asctime)s %(levelname)s %(name)s: %(message)s")
        self.journal = journal

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record).replace("\n", " | ")  # one line per event
        if self.journal:
            return f"<{self.PRIORITIES.get(record.levelno, 6)}>{text}"
        return text


def setup_logging(level: str) -> None:
    """Replace the root logger's handlers by one stderr handler at ``level`` (a level name)."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JournalFormatter(bool(os.environ.get("JOURNAL_STREAM"))))
    root.addHandler(handler)
    root.setLevel(level.upper())
