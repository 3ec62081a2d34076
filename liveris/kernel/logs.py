"""Logging of the services, and zenoh's errors as one readable line."""

from __future__ import annotations

import logging
import os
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


# zenoh's session logs its whole configuration at debug level, user passwords
# included; no other target prints them (checked at trace level, router and client).
SECRET_LOG_TARGET = "zenoh::api::session"
# tracing's levels by name and number; a directive of a target alone means trace
_QUIET_LEVELS = frozenset({"off", "error", "warn", "info", "0", "1", "2", "3"})
_QUIET_SECRET_DIRECTIVE = re.compile(
    re.escape(SECRET_LOG_TARGET) + "=(?i:" + "|".join(sorted(_QUIET_LEVELS)) + ")"
)


def log_filter_without_secrets(rust_log: str) -> str:
    """RUST_LOG with the target that prints passwords held at info whenever some
    directive could let its debug line through, the user's own directives for that
    target included."""
    directives = [d.strip() for d in rust_log.split(",") if d.strip()]
    verbose = False
    for d in directives:
        level = d.rsplit("=", 1)[1] if "=" in d else d
        # "zenoh" alone (a target, no level) enables everything of it, like trace
        verbose |= level.strip().lower() not in _QUIET_LEVELS
    if not verbose:
        return rust_log

    def secret(d: str) -> bool:
        return d.split("=", 1)[0].strip().startswith(SECRET_LOG_TARGET)

    # The user's own quieter level for it stays (zenoh::api::session=off became info),
    # spelled exactly: tracing drops a directive it cannot parse ("...session =off"),
    # and the louder one for "zenoh" then applied, passwords and all.
    quiet = [d for d in directives if _QUIET_SECRET_DIRECTIVE.fullmatch(d)]
    kept = [d for d in directives if not secret(d)]
    return ",".join([*kept, *quiet] if quiet else [*kept, f"{SECRET_LOG_TARGET}=info"])


def init_zenoh_log() -> None:
    """zenoh's own errors (a transport closed, a link refused) into the service's log,
    where they are otherwise never seen (zenoh writes them to stdout); ``RUST_LOG``
    (e.g. ``zenoh=debug``) overrides, without the configuration dump that would put
    passwords into the log. Only for the services: a command's stdout is its output."""
    import zenoh

    if os.environ.get("RUST_LOG"):
        os.environ["RUST_LOG"] = log_filter_without_secrets(os.environ["RUST_LOG"])
    zenoh.init_log_from_env_or("error")
