"""benchmarks.tiger_policy_value: the exact expected return of a stationary Tiger policy pi(a | net listens)
agrees with a Monte-Carlo simulation of the file's dynamics and stays below the optimal value."""
import numpy as np

from benchmarks.tiger import DEFAULT_FILE, optimal_value
from benchmarks.tiger_policy_value import policy_value

H = 20


def threshold_policy(k: int) -> np.ndarray:
    """Listen until the net count reaches k, then open the door the evidence points away from."""
    pi = np.zeros((2 * H + 1, 3))
    for i, n in enumerate(range(-H, H + 1)):
        pi[i, 0 if abs(n) < k else (2 if n > 0 else 1)] = 1.0
    return pi


def simulate(k: int, episodes: int, seed: int) -> np.ndarray:
    """Discounted returns of the threshold-k policy on Tiger (0.85 listens, -1 / +10 / -100, 0.95)."""
    rng = np.random.default_rng(seed)
    tiger = rng.integers(0, 2, episodes)                  # 0: left
    net = np.zeros(episodes, dtype=int)
    ret = np.zeros(episodes)
    for t in range(H):
        listen = np.abs(net) < k
        hear_left = np.where(tiger == 0, rng.random(episodes) < 0.85, rng.random(episodes) < 0.15)
        open_left = net < 0                               # evidence for tiger-right: open left
        wrong = np.where(open_left, tiger == 0, tiger == 1)
        r = np.where(listen, -1.0, np.where(wrong, -100.0, 10.0))
        ret += 0.95 ** t * r
        net = np.where(listen, net + np.where(hear_left, 1, -1), 0)
        tiger = np.where(listen, tiger, rng.integers(0, 2, episodes))
    return ret


def test_policy_value_matches_a_simulation_and_the_optimum_bounds_it():
    opt = optimal_value(DEFAULT_FILE, H)
    for k in (1, 2, 3):
        v = policy_value(threshold_policy(k), H)
        r = simulate(k, 200_000, seed=k)
        assert abs(v - r.mean()) < 4 * r.std() / np.sqrt(r.size)
        assert v <= opt + 1e-6
    assert abs(policy_value(threshold_policy(2), H) - 11.636) < 1e-3   # the reward-optimal rule (issue 22)
