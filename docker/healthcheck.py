"""Container health check: exit 0 when GET URL answers HTTP 200, else 1 (stdlib only, no curl).

    python /opt/safecontract/healthcheck.py [URL]

URL defaults to $SAFECONTRACT_HEALTHCHECK_URL, else http://127.0.0.1:8765/healthz. The reason for
a failure goes to stderr, which Docker keeps in ``docker inspect`` (State.Health.Log).
"""

from __future__ import annotations

import os
import sys
import urllib.error
import urllib.request

DEFAULT_URL = "http://127.0.0.1:8765/healthz"
TIMEOUT_S = 3.0


def check(url: str, timeout: float = TIMEOUT_S) -> tuple[bool, str]:
    """(healthy, message) for one GET of ``url``; only HTTP 200 is healthy."""
    if not url.startswith(("http://", "https://")):
        return False, f"not an http(s) URL: {url!r}"
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:  # noqa: S310 (scheme checked)
            status = response.status
    except urllib.error.HTTPError as exc:  # 4xx/5xx arrive as exceptions
        return False, f"{url} answered HTTP {exc.code}"
    except (urllib.error.URLError, OSError, ValueError) as exc:
        return False, f"{url} unreachable: {exc}"
    if status != 200:
        return False, f"{url} answered HTTP {status}"
    return True, f"{url} answered HTTP 200"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1:
        print("usage: healthcheck.py [URL]", file=sys.stderr)
        return 2
    url = args[0] if args else os.environ.get("SAFECONTRACT_HEALTHCHECK_URL", DEFAULT_URL)
    ok, message = check(url)
    print(message, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
