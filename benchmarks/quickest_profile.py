"""Print the profile with the lowest ms per env step at one batch in an env_throughput JSON.

python benchmarks/quickest_profile.py env.json --batch 128
"""

import json
import os
import sys

from _args import positive_int

from mbvd_jax.cli import OneLineParser, run_main


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("json", nargs="+", help="env_throughput JSONs; missing files are skipped")
    p.add_argument("--batch", type=positive_int, required=True)
    args = p.parse_args(argv)
    rows = []
    # Missing files are skipped: run_gpu.sh passes the JSONs of phases that may not have run.
    for path in filter(os.path.exists, args.json):
        try:
            with open(path) as f:
                found = json.load(f)["rows"]
        except (OSError, ValueError, KeyError, TypeError):
            p.error(f"{path}: not an env_throughput JSON")
        # The MaMuJoCo rows (--mamujoco) time no suite step.
        rows += [r for r in found if r.get("batch") == args.batch and "suite_ms_per_step" in r]
    if not rows:
        p.error(f"{' '.join(args.json)}: no suite rows at batch {args.batch}")
    print(min(rows, key=lambda r: r["suite_ms_per_step"])["profile"])


if __name__ == "__main__":
    sys.exit(run_main(main))
