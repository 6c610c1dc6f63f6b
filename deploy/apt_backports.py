"""Print a deb822 stanza for bookworm-backports that reuses the mirror of the machine's own bookworm source.

The software Vulkan driver ManiSkill2 needs (Mesa 25 lavapipe) is only in bookworm-backports. We take
the URI and keyring from the existing apt configuration instead of naming a mirror ourselves, so the
machine keeps using whatever mirror (or proxy, or snapshot) it was set up with.
"""

import re
import sys
from pathlib import Path

SOURCES_DIR = Path("/etc/apt/sources.list.d")
LEGACY_LIST = Path("/etc/apt/sources.list")


def _deb822_stanzas(text: str) -> list[dict[str, str]]:
    stanzas = []
    for block in re.split(r"\n\s*\n", text):
        fields = {}
        for line in block.splitlines():
            if line.startswith("#") or ":" not in line:
                continue
            key, value = line.split(":", 1)
            fields[key.strip().lower()] = value.strip()
        if fields:
            stanzas.append(fields)
    return stanzas


def find_bookworm_mirror() -> tuple[str, str | None]:
    """Return (uri, signed_by) of the configured plain `bookworm` suite."""
    for path in sorted(SOURCES_DIR.glob("*.sources")):
        for stanza in _deb822_stanzas(path.read_text()):
            if "bookworm" in stanza.get("suites", "").split() and "deb" in stanza.get("types", "").split():
                return stanza["uris"].split()[0], stanza.get("signed-by")
    candidates = [LEGACY_LIST, *sorted(SOURCES_DIR.glob("*.list"))]
    for path in candidates:
        if not path.is_file():
            continue
        for line in path.read_text().splitlines():
            match = re.match(r"^deb\s+(\[[^\]]*\]\s+)?(\S+)\s+bookworm\s", line)
            if match:
                return match.group(2), None
    raise SystemExit("setup: no apt source for Debian bookworm found; add one, then rerun deploy/setup.sh")


def main() -> None:
    uri, signed_by = find_bookworm_mirror()
    lines = ["Types: deb", f"URIs: {uri}", "Suites: bookworm-backports", "Components: main"]
    if signed_by:
        lines.append(f"Signed-By: {signed_by}")
    sys.stdout.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
