"""Policy serving over WebSocket (`limode serve`), its client and the episodes run through it."""
from limode.serve.client import Client, ServerError
from limode.serve.server import PolicyServer, ServeConfig

__all__ = ["Client", "ServerError", "PolicyServer", "ServeConfig", "remote_episodes"]


def remote_episodes(url: str, benchmark_name: str, task: str, seeds: list[int], max_steps: int,
                    obs_mode: str = "state", image_size: int = 64, api_key: str | None = None,
                    concurrency: int | None = None) -> list[bool]:
    """`limode eval --server`: the episodes of `task` (one per seed) run closed loop through a
    server, one connection per episode, episodes in parallel threads so the server batches them."""
    from concurrent.futures import ThreadPoolExecutor

    from limode.benchmarks import get_benchmark

    bench = get_benchmark(benchmark_name)

    def episode(seed: int) -> bool:
        env = bench.make_env(task, obs_mode, image_size)
        try:
            with Client(url, api_key) as c:
                c.reset(task=task)
                obs = bench.to_policy_obs(env.reset(seed))
                for _ in range(max_steps):
                    obs, ok = env.step(c.act(obs))
                    obs = bench.to_policy_obs(obs)
                    if ok:
                        return True
            return False
        finally:
            env.close()

    with ThreadPoolExecutor(max_workers=concurrency or len(seeds)) as pool:
        return list(pool.map(episode, seeds))
