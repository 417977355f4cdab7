"""Runs ../shared/peers/torch_mandril_step.py with its CNN's hidden widths changed.

    PEER_PYTHON experiments/bench/torch_peer_widths.py --widths 64,64,32,32 --tasks 16 --json

The peer's source is executed unchanged but for the four hidden widths of its Table 2
CNN (`nn.Sequential` of five `nn.Conv2d`), so that the cpu config's CNN (64-64-32-32)
is timed the same way as the paper's. The replacement must match the peer's layer
lines exactly once each; otherwise this stops rather than time another network.
"""

from __future__ import annotations

import pathlib
import sys

PEER = pathlib.Path(__file__).resolve().parents[3] / "shared" / "peers" / "torch_mandril_step.py"
PAPER = (256, 128, 64, 64)


def patched_source(text: str, widths: tuple[int, ...]) -> str:
    """The peer's source with the CNN's hidden widths PAPER replaced by `widths`."""
    a, b, c, d = PAPER
    w1, w2, w3, w4 = widths
    layers = {f"nn.Conv2d(C, {a}, 8, 2, padding=3)": f"nn.Conv2d(C, {w1}, 8, 2, padding=3)",
              f"nn.Conv2d({a}, {b}, 4, 2, padding=1)": f"nn.Conv2d({w1}, {w2}, 4, 2, padding=1)",
              f"nn.Conv2d({b}, {c}, 3, 1, 1)": f"nn.Conv2d({w2}, {w3}, 3, 1, 1)",
              f"nn.Conv2d({c}, {d}, 3, 1, 1)": f"nn.Conv2d({w3}, {w4}, 3, 1, 1)",
              f"nn.Conv2d({d}, 1, 1)": f"nn.Conv2d({w4}, 1, 1)"}
    for old, new in layers.items():
        if text.count(old) != 1:
            raise SystemExit(f"{PEER}: expected the layer {old!r} once; the peer changed, so "
                             "its widths cannot be replaced safely.")
        text = text.replace(old, new)
    return text


def main() -> None:
    argv = sys.argv[1:]
    if "--widths" not in argv or argv.index("--widths") + 1 >= len(argv):
        raise SystemExit("usage: torch_peer_widths.py --widths W1,W2,W3,W4 [peer options]")
    i = argv.index("--widths")
    try:
        widths = tuple(int(w) for w in argv[i + 1].split(","))
    except ValueError:
        widths = ()
    if len(widths) != 4 or min(widths) < 1:
        raise SystemExit(f"--widths takes four comma-separated ints >= 1, got {argv[i + 1]!r}")
    source = patched_source(PEER.read_text(), widths)
    sys.argv = [str(PEER), *argv[:i], *argv[i + 2:]]
    exec(compile(source, str(PEER), "exec"), {"__name__": "__main__", "__file__": str(PEER)})


if __name__ == "__main__":
    main()
