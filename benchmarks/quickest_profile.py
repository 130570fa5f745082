"""Print the profile with the lowest ms per env step at one batch in an env_throughput JSON.

python benchmarks/quickest_profile.py env.json --batch 128
"""

import argparse
import json
import os


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("json", nargs="+")
    p.add_argument("--batch", type=int, required=True)
    args = p.parse_args()
    rows = []
    for path in filter(os.path.exists, args.json):
        with open(path) as f:
            rows += [r for r in json.load(f)["rows"] if r["batch"] == args.batch]
    if not rows:
        raise SystemExit(f"{' '.join(args.json)}: no rows at batch {args.batch}")
    print(min(rows, key=lambda r: r["suite_ms_per_step"])["profile"])


if __name__ == "__main__":
    main()
