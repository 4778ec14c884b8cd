"""Container health check: exit 0 when ``URL`` answers 200 (a service's ``/readyz``),
1 otherwise, with the reason on stderr (``docker inspect`` shows it).

    python /app/docker/healthcheck.py http://127.0.0.1:8001/readyz [TIMEOUT_S]

Standard library only, so it runs in any image that has python.
"""

from __future__ import annotations

import sys
import urllib.error
import urllib.request


def check(url: str, timeout: float = 3.0) -> tuple[bool, str]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            return resp.status == 200, f"{url}: {resp.status}"
    except urllib.error.HTTPError as exc:  # 503 until the model is loaded and warmed up
        body = exc.read(300).decode("utf-8", "replace")
        return False, f"{url}: {exc.code} {body}"
    except (urllib.error.URLError, OSError) as exc:
        return False, f"{url}: {exc}"


def main(argv: list[str]) -> int:
    if not 1 <= len(argv) <= 2:
        print("usage: healthcheck.py URL [TIMEOUT_S]", file=sys.stderr)
        return 2
    ok, message = check(argv[0], float(argv[1]) if len(argv) > 1 else 3.0)
    print(message, file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
