"""One LiMoEAM layer's frozen-expert mixture at 100 experts (960 tokens, top-2, rank 8), forward
and backward, in five formulations (today's grouped path first), checked equal to the first and timed (ms, medians
of 6 interleaved rounds in one process, one thread; docs/speed.md).

    python scripts/grouped_alternatives.py

Takes no arguments (a fixed, seeded measurement); prints one line per layer shape and routing.
"""
import statistics as st
import sys
import time

from _cli import Parser

N, n, k, r = 960, 100, 2, 8

def routing(conc):
    if conc:  # a few experts take most tokens
        p = torch.full((n - 1,), 0.2 / (n - 4)); p[:3] = 0.8 / 3
    else:
        p = torch.full((n - 1,), 1.0 / (n - 1))
    ids = torch.stack([torch.multinomial(p, k, replacement=False) for _ in range(N)])
    return ids

def current(x, A3, B3, ids, w):
    pick = torch.arange(ids.numel())
    e = ids.reshape(-1)
    order = e.argsort(stable=True)
    pick = pick.index_select(0, order)
    return grouped_pairs_mix(x, A3, B3, pick // k, e.index_select(0, order), w.reshape(-1).index_select(0, pick))

def gather_bmm(x, A3, B3, ids, w):
    e = ids.reshape(-1)
    xs = x.repeat_interleave(k, 0)  # (M, C_in) token-major
    z = torch.bmm(xs.unsqueeze(1), A3.index_select(0, e)).squeeze(1) * w.reshape(-1, 1)
    ys = torch.bmm(z.unsqueeze(1), B3.index_select(0, e)).squeeze(1)  # (M, C_out)
    return ys.view(N, k, -1).sum(1)

def gather_mul(x, A3, B3, ids, w):
    e = ids.reshape(-1)
    xs = x.repeat_interleave(k, 0)
    z = (xs.unsqueeze(-1) * A3.index_select(0, e)).sum(1) * w.reshape(-1, 1)
    ys = (z.unsqueeze(-1) * B3.index_select(0, e)).sum(1)
    return ys.view(N, k, -1).sum(1)

def dense(x, A3, B3, ids, w):
    A = A3.transpose(0, 1).reshape(A3.shape[1], -1)  # (C_in, n r)
    B = B3.reshape(-1, B3.shape[2])
    W = torch.zeros(N, n - 1).scatter(1, ids, w)
    return lowrank_mix(x, A, B, W, torch.arange(n - 1).repeat_interleave(r))

def hybrid(x, A3, B3, ids, w):  # dense A side, grouped-free gathered B side
    A = A3.transpose(0, 1).reshape(A3.shape[1], -1)
    Z = (x @ A).view(N, n - 1, r)
    z = Z.gather(1, ids.unsqueeze(-1).expand(-1, -1, r)) * w.unsqueeze(-1)  # (N, k, r)
    Bs = B3.index_select(0, ids.reshape(-1)).view(N, k * r, -1)
    return torch.bmm(z.view(N, 1, k * r), Bs).squeeze(1)

def main(argv: list[str]) -> int:
    global torch, grouped_pairs_mix, lowrank_mix  # the formulations' modules, imported after the arguments
    Parser(__file__, __doc__).parse_args(argv)
    import torch
    from limode.moe.dymoes import grouped_pairs_mix, lowrank_mix

    torch.set_num_threads(1)
    torch.manual_seed(0)
    forms = dict(current=current, gather_bmm=gather_bmm, gather_mul=gather_mul, hybrid=hybrid, dense=dense)
    for cin, cout in ((64, 64), (64, 256), (256, 64)):
        for conc in (False, True):
            A3 = torch.randn(n - 1, cin, r) / cin ** 0.5
            B3 = torch.randn(n - 1, r, cout) / r ** 0.5
            ids = routing(conc)
            x0 = torch.randn(N, cin); w0 = torch.rand(N, k); g = torch.randn(N, cout)
            ref = None; times = {f: [] for f in forms}
            for rnd in range(7):
                for name, f in forms.items():
                    x = x0.clone().requires_grad_(); w = w0.clone().requires_grad_()
                    t = time.perf_counter()
                    y = f(x, A3, B3, ids, w); y.backward(g)
                    times[name].append(time.perf_counter() - t)
                    if rnd == 0:
                        if ref is None: ref = (y.detach(), x.grad, w.grad)
                        else:
                            ok = all(torch.allclose(a, b, atol=1e-4, rtol=1e-4) for a, b in zip(ref, (y.detach(), x.grad, w.grad)))
                            assert ok, name
            print(f"{cin}x{cout} {'conc' if conc else 'bal '}: " + "  ".join(f"{nm} {st.median(v[1:])*1e3:.2f}" for nm, v in times.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
