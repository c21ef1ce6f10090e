"""What a run put on the wire, as a bag holds it, without what differs from run to run: every round element
(batch messages split into their elements) with every field but its header stamp and the env's run id, keyed by
(part, episode, step). Two runs of the same command and seed hold the same elements field for field; the
message grouping of a batched run (which elements travel together) depends on timing, so elements are compared.

    python test/wire.py BAG_A BAG_B        # exit 1 and the first differences when they do not hold the same
    python test/wire.py --fingerprint BAG  # {key: digest of its contents} as JSON: a reference to commit
    python test/wire.py BAG REFERENCE.json # a bag against such a reference (test/test_wire.py)
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hcrl_ros.bags.episodes import _BATCH_OF_TYPE, _PART_OF_TYPE  # noqa: E402
from hcrl_ros.bags.reader import iter_messages  # noqa: E402

VARYING = {"header", "run_id", "stamp"}  # per run: the clock and the env's random run id


def plain(value):
    """A decoded message (or element, or field) as JSON-able values, VARYING fields left out."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return hashlib.sha256(bytes(value)).hexdigest()[:16]
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, float):
        return round(value, 9)
    if hasattr(value, "tolist"):  # NumPy arrays and scalars
        return plain(value.tolist())
    names = getattr(type(value), "__slots__", None) or (vars(value) if hasattr(value, "__dict__") else None)
    if names is None:
        return value
    return {name: plain(getattr(value, name)) for name in names if name not in VARYING}


def elements(bag) -> dict[str, list]:
    """{'part episode step': [content, ...]}: each distinct content once (a re-sent copy is the same element)."""
    found: dict[str, list] = {}
    for m in iter_messages(bag):
        if m.type in _BATCH_OF_TYPE:
            part, layout = _BATCH_OF_TYPE[m.type]
            items = layout.split(m.message)
        elif m.type in _PART_OF_TYPE:
            part, items = _PART_OF_TYPE[m.type], [m.message]
        else:
            continue
        for item in items:
            content = plain(item)
            key = f"{part} {content.get('episode')} {content.get('step', '-')}"
            if content not in found.setdefault(key, []):
                found[key].append(content)
    return found


def differences(a: dict, b: dict, most: int = 10) -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            out.append(f"{key}: {json.dumps(a.get(key))[:300]} != {json.dumps(b.get(key))[:300]}")
            if len(out) >= most:
                break
    return out


def fingerprint(found: dict[str, list]) -> dict[str, str]:
    """{key: the first 16 hex digits of the SHA-256 of its contents' JSON}: small enough to commit."""
    return {key: hashlib.sha256(json.dumps(contents, sort_keys=True).encode()).hexdigest()[:16]
            for key, contents in sorted(found.items())}


def load(path) -> dict:
    """A bag's elements, or a reference's fingerprint (a .json file), comparable with the other's kind."""
    return json.loads(Path(path).read_text()) if str(path).endswith(".json") else elements(path)


if __name__ == "__main__":
    if sys.argv[1] == "--fingerprint":
        print(json.dumps(fingerprint(elements(sys.argv[2])), indent=0, sort_keys=True))
        raise SystemExit(0)
    a, b = load(sys.argv[1]), load(sys.argv[2])
    if str(sys.argv[2]).endswith(".json"):
        a = fingerprint(a)
    diff = differences(a, b)
    print("\n".join(diff) or "same elements")
    raise SystemExit(1 if diff else 0)
