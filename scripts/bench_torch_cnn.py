"""PPO's Atari update in plain PyTorch, the yardstick of `scripts/bench-atari-ppo`.

Two separate Nature-CNN torsos (policy: logits over the game's actions; critic: one value), as rlx-rs's
ppo and RL-X build them, trained with Adam on minibatches of 256 stacked 4x84x84 frames: one PPO
minibatch step is the clipped surrogate loss with an entropy bonus plus the value loss, backward through both
torsos, global-norm clipping, and one Adam step each. Acting is the policy's and critic's forward pass on 8
observations with no graph. Prints JSON: seconds per minibatch step and per acting pass.

Usage: bench_torch_cnn.py THREADS [MINIBATCH_STEPS] [ACTIONS] [ACTING_PASSES]
"""

import json
import sys
import time

import torch
import torch.nn as nn


def nature_cnn(outputs: int) -> nn.Module:
    # 84x84 -> 20x20 -> 9x9 -> 7x7, then 512 units.
    return nn.Sequential(
        nn.Conv2d(4, 32, 8, stride=4),
        nn.ReLU(),
        nn.Conv2d(32, 64, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 64, 3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(64 * 7 * 7, 512),
        nn.ReLU(),
        nn.Linear(512, outputs),
    )


def main() -> None:
    threads = int(sys.argv[1])
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 16
    actions = int(sys.argv[3]) if len(sys.argv) > 3 else 4
    acting_passes = int(sys.argv[4]) if len(sys.argv) > 4 else 1024
    torch.set_num_threads(threads)
    torch.manual_seed(1)
    policy, critic = nature_cnn(actions), nature_cnn(1)
    policy_optimizer = torch.optim.Adam(policy.parameters(), lr=2.5e-4, eps=1e-5)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=2.5e-4, eps=1e-5)

    minibatch = 256
    frames = torch.randint(0, 256, (minibatch, 4, 84, 84), dtype=torch.uint8)
    taken = torch.randint(0, actions, (minibatch,))
    old_log_prob = torch.full((minibatch,), -1.386)
    advantages = torch.randn(minibatch)
    returns = torch.randn(minibatch)

    def minibatch_step() -> None:
        x = frames.float() / 255.0
        logits = policy(x)
        distribution = torch.distributions.Categorical(logits=logits)
        log_prob = distribution.log_prob(taken)
        ratio = (log_prob - old_log_prob).exp()
        surrogate = torch.min(ratio * advantages, ratio.clamp(0.9, 1.1) * advantages)
        policy_loss = -surrogate.mean() - 0.01 * distribution.entropy().mean()
        value_loss = 0.5 * ((critic(x).squeeze(1) - returns) ** 2).mean()
        policy_optimizer.zero_grad()
        critic_optimizer.zero_grad()
        (policy_loss + value_loss).backward()
        nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
        nn.utils.clip_grad_norm_(critic.parameters(), 0.5)
        policy_optimizer.step()
        critic_optimizer.step()

    acting_frames = frames[:8]

    def acting_pass() -> None:
        with torch.no_grad():
            x = acting_frames.float() / 255.0
            torch.distributions.Categorical(logits=policy(x)).sample()
            critic(x)

    for _ in range(2):
        minibatch_step()
        acting_pass()
    start = time.perf_counter()
    for _ in range(steps):
        minibatch_step()
    step_seconds = (time.perf_counter() - start) / steps
    start = time.perf_counter()
    for _ in range(acting_passes):
        acting_pass()
    acting_seconds = (time.perf_counter() - start) / acting_passes
    print(json.dumps({"threads": threads, "minibatch_step_seconds": step_seconds,
                      "acting_pass_seconds": acting_seconds}))


if __name__ == "__main__":
    main()
