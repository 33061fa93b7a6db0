"""`python -m asymloc_jax.models [--json]`: the presets and shipped students."""

import argparse
import json
import sys

from asymloc_jax.models import registry


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.models",
                                 description="List the model presets and shipped students.")
    ap.add_argument("--json", action="store_true", help="print a JSON list")
    args = ap.parse_args(argv)
    rows = registry.table()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    hdr = f"{'name':24s} {'family':10s} {'role':8s} {'params':>9s} {'GMACs@224':>10s} " \
          f"{'GMACs@480x640':>14s} {'pretrained':>10s}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['name']:24s} {r['family']:10s} {r['role']:8s} {r['params']:9,d} "
              f"{r['gmacs_224']:10.3f} {r['gmacs_480x640']:14.3f} {str(r['pretrained']):>10s}")
    print("\nGMACs: analytic conv multiply-accumulates for one image; SiLK-family nets "
          "are counted with same-size maps (as the paper's 47.3 G for SiLK at 224x224).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
