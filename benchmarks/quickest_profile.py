"""Print the profile with the lowest ms per env step at one batch in an env_throughput JSON.

python benchmarks/quickest_profile.py env.json --batch 128
"""

import argparse
import json


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("json")
    p.add_argument("--batch", type=int, required=True)
    args = p.parse_args()
    with open(args.json) as f:
        rows = [r for r in json.load(f)["rows"] if r["batch"] == args.batch]
    if not rows:
        raise SystemExit(f"{args.json}: no rows at batch {args.batch}")
    print(min(rows, key=lambda r: r["suite_ms_per_step"])["profile"])


if __name__ == "__main__":
    main()
