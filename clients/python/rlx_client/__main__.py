"""Serves a Gymnasium env to rlx-rs's socket env (or RL-X's):

    python3 -m rlx_client --env Pendulum-v1 --port 5555 [--seed 1] [--binary] [--nr-envs K]

With --nr-envs K, serves K copies on ports port..port+K-1 (one thread each; copy i seeded seed + i).
Actions arrive in [-1, 1] and are rescaled to the env's bounds. Needs gymnasium and numpy; the protocol
itself (rlx_client.RlxClient) needs only the standard library.
"""

import argparse
import sys
import threading

from . import RefusedError, RlxClient


# Ports whose server refused their client (each copy runs on its own thread).
REFUSED = []


def serve(env_id, host, port, seed, binary, episodes, token):
    import gymnasium as gym
    import numpy as np

    env = gym.make(env_id)
    low, high = env.action_space.low, env.action_space.high
    client = RlxClient(host, port, action_count=int(np.prod(env.action_space.shape)),
                       observation_count=int(np.prod(env.observation_space.shape)), binary=binary, token=token)
    observation, _ = env.reset(seed=seed)
    client.send_observation(observation.ravel())
    finished = 0
    try:
        while episodes is None or finished < episodes:
            action = np.clip(np.asarray(client.receive_action(), dtype=np.float64), -1.0, 1.0)
            scaled = low + (action + 1.0) * 0.5 * (high - low)
            observation, reward, terminated, truncated, _ = env.step(scaled.astype(env.action_space.dtype))
            client.send_step(observation.ravel(), reward, terminated, truncated)
            if terminated or truncated:
                finished += 1
                observation, _ = env.reset()
                client.send_observation(observation.ravel())
    except RefusedError as refusal:
        print(f"rlx_client: the server on port {port} refused this client: {refusal}", file=sys.stderr)
        REFUSED.append(port)
    except ConnectionError:
        pass  # training ended: the server closed the connection
    finally:
        client.close()


def main():
    parser = argparse.ArgumentParser(prog="python3 -m rlx_client", description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, help="a Gymnasium id with a Box action space, e.g. Pendulum-v1")
    parser.add_argument("--host", default="localhost")
    parser.add_argument("--port", type=int, default=5555)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--nr-envs", type=int, default=1)
    parser.add_argument("--binary", action="store_true", help="use the binary frames instead of JSON")
    parser.add_argument("--episodes", type=int, default=None, help="stop after this many episodes per copy")
    parser.add_argument("--token", default=None,
                        help="the server's shared secret (default: the RLX_SOCKET_TOKEN environment variable)")
    args = parser.parse_args()
    threads = [threading.Thread(target=serve, args=(args.env, args.host, args.port + i, args.seed + i, args.binary,
                                                    args.episodes, args.token)) for i in range(args.nr_envs)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if REFUSED:
        sys.exit(1)


if __name__ == "__main__":
    main()
