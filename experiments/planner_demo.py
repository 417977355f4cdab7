"""Thin main: plan on a toy grid and draw the result (`jmandril demo planner`)."""

import argparse

from jmandril import demo

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="runs/planner-demo")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    demo.planner_demo(out=args.out, seed=args.seed)
