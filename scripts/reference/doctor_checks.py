#!/usr/bin/env python3
"""The named checks of an `ogd doctor --json` report, printed; exit 1 unless every one is OK (a check
missing from the report counts as failed). gpu-check's `doctor-kernels` holds ogd's GPU kernels to
their composites this way without requiring the multi-GPU checks a one-card machine cannot pass.
    python3 scripts/reference/doctor_checks.py DOCTOR.json NAME [NAME ...]
"""
import json
import sys


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    checks = {c["name"]: c for c in json.load(open(sys.argv[1]))["checks"]}
    bad = []
    for name in sys.argv[2:]:
        c = checks.get(name)
        status = str(c["status"]).upper() if c else "ABSENT"
        print(f"{status:8} {name:18} {c['detail'] if c else ''}")
        if status != "OK":
            bad.append(name)
    sys.exit(f"not OK: {', '.join(bad)}" if bad else 0)


if __name__ == "__main__":
    main()
