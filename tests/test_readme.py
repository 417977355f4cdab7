"""The README's library example runs as written, and the README stays short."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_library_example_runs_and_its_adaptation_fits_the_demos(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) == 2
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102
    out = capsys.readouterr().out
    assert "NLL under the zero reward" in out and "EVD after 5 steps" in out
    # The second block (your own tasks) runs after the first, as a reader would.
    exec(compile(blocks[1], "README.md", "exec"), namespace)  # noqa: S102
    out = capsys.readouterr().out
    nll = float(out.split("its own reward:")[1])
    assert np.isfinite(nll) and nll > 0
    np.testing.assert_array_equal(namespace["demos"], namespace["states"])
    # What the example computes is what it says: a finite, nonzero meta-gradient, and
    # an adaptation that lowers the loss on D_tr; its EVD is a finite value >= 0.
    jax, maml = namespace["jax"], namespace["maml"]
    grads = [np.asarray(g) for g in jax.tree_util.tree_leaves(namespace["meta_grad"])]
    assert all(np.isfinite(g).all() for g in grads) and any(np.abs(g).max() > 0 for g in grads)
    mdp, net, task = namespace["mdp"], namespace["net"], namespace["task"]
    before = maml.irl_loss(namespace["params"], mdp, net.apply, task.train)
    after = maml.irl_loss(namespace["phi"], mdp, net.apply, task.train)
    assert float(after) < float(before)
    evd = float(namespace["jm"].evd_of_reward(mdp, namespace["true_reward"],
                                              net.apply(namespace["phi"], namespace["image"])))
    assert 0.0 <= evd < np.inf


def test_the_readme_is_at_most_250_lines():
    assert len(README.read_text().splitlines()) <= 250
