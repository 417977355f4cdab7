"""imitation's MCE IRL on a task written by `irl_beside_imitation.py`; run it with the
peer venv's python (torch + imitation 1.0.1, as in ../shared/peers/README.md), never
from jmandril's.

    PEER_PYTHON experiments/bench/mceirl_peer.py --task T.npz --out D.npz

The task file holds the MDP (transition [S, A, S], init [S], horizon), the demos
(states [N, T+1], actions [N, T]) or an exact occupancy (`occupancy` [S], summed over
t = 0..T as imitation counts it), the Adam rate and the iteration count. It writes the
learned reward's occupancy D [T+1, S] and the seconds the training took.
"""
import argparse
import time

import numpy as np
import torch as th
from imitation.algorithms import mce_irl
from imitation.data import types
from imitation.rewards import reward_nets
from seals import base_envs

p = argparse.ArgumentParser()
p.add_argument("--task", required=True)
p.add_argument("--out", required=True)
args = p.parse_args()

task = np.load(args.task)
P, init, T = task["transition"], task["init"], int(task["horizon"])
S = P.shape[0]
env = base_envs.TabularModelPOMDP(transition_matrix=P, observation_matrix=np.eye(S),
                                  reward_matrix=np.zeros(S), horizon=T,
                                  initial_state_dist=init)
if "occupancy" in task:
    demos = task["occupancy"]
else:
    demos = [types.Trajectory(obs=s, acts=a, infos=None, terminal=True)
             for s, a in zip(task["states"], task["actions"], strict=True)]
th.manual_seed(int(task["seed"]))
net = reward_nets.BasicRewardNet(env.observation_space, env.action_space, hid_sizes=[],
                                 use_action=False, use_next_state=False, use_done=False)
algo = mce_irl.MCEIRL(demos, env, net, rng=np.random.default_rng(int(task["seed"])),
                      optimizer_kwargs={"lr": float(task["lr"])}, linf_eps=0.0,
                      grad_l2_eps=0.0, log_interval=None)
t0 = time.perf_counter()
algo.train(max_iter=int(task["iterations"]))
seconds = time.perf_counter() - t0
with th.no_grad():
    reward = net(th.as_tensor(np.eye(S), dtype=net.dtype), None, None, None).numpy()
D, _ = mce_irl.mce_occupancy_measures(env, reward=reward.reshape(S))
np.savez(args.out, occupancy=D, seconds=seconds)
