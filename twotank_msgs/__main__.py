"""``python -m twotank_msgs schema``: print the JSON schema of every message (and the version)."""

import argparse
import json
import sys

import msgspec

from . import ALL_MESSAGES, SCHEMA_VERSION, STREAM_TYPES, Batch, keys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m twotank_msgs", description=__doc__)
    ap.add_argument("command", choices=["schema", "version"])
    args = ap.parse_args(argv)
    if args.command == "version":
        print(SCHEMA_VERSION)
        return 0
    (schemas, components) = msgspec.json.schema_components(ALL_MESSAGES + (Batch,), ref_template="#/$defs/{name}")
    doc = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "twotank_msgs",
        "version": SCHEMA_VERSION,
        "streams": {s.value: t.__name__ for s, t in STREAM_TYPES.items()},
        # lock-step observers' feed: a Batch of these streams' messages on twotank/<rig>/batch/<stream>
        "batches": sorted(s.value for s in keys.SAMPLED),
        "messages": schemas,
        "$defs": components,
    }
    json.dump(doc, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
