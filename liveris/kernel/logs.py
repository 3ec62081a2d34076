"""Logging of the services, and zenoh's errors as one readable line."""

from __future__ import annotations

import logging
import re

log = logging.getLogger("liveris")


_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")
_JSON5_MESSAGE = re.compile(r'Json5Err\(Message \{ msg: "(.*?)"')


def zenoh_error_text(exc: BaseException) -> str:
    """zenoh's error as one readable line: without the Rust source paths it appends and
    the parser's wrapping (what a user needs is the message, not zenoh's build tree)."""
    text = str(exc)
    m = _JSON5_MESSAGE.search(text)
    if m:
        text = m.group(1)
    text = _RUST_LOCATION.sub("", text).strip()
    return " ".join(text.split()) or type(exc).__name__


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(message)s",
    )
