#!/usr/bin/env python3
"""Writes dense{N}.toml: a dense, stable, fully coupled LTI model of N states (issue #11 item 5).

F = -0.05 I + 0.02 (A - Aᵀ)/√N + 0.005 B/√N with A, B uniform on [-1, 1] (seeded), so every
entry of F, Φ and Qd is nonzero; G = I, Q = 0.01 I, P0 = I; dt = 0.01 s, 1000 steps, 1000 runs.
Run: python3 benches/scenarios/gen_dense.py 100 > benches/scenarios/dense100.toml
"""
import random
import sys

n = int(sys.argv[1])
rng = random.Random(n)
a = [[rng.uniform(-1, 1) for _ in range(n)] for _ in range(n)]
b = [[rng.uniform(-1, 1) for _ in range(n)] for _ in range(n)]
s = n ** 0.5
f = [[(-0.05 if i == j else 0.0) + 0.02 * (a[i][j] - a[j][i]) / s + 0.005 * b[i][j] / s
      for j in range(n)] for i in range(n)]


def mat(m):
    return "[\n" + "".join("  [" + ", ".join(repr(v) for v in row) + "],\n" for row in m) + "]"


eye = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
print(f"""# Bench: a dense, stable, fully coupled LTI model of {n} states (issue #11), written by
# benches/scenarios/gen_dense.py {n}. F = -0.05 I + 0.02 (A - A^T)/sqrt(n) + 0.005 B/sqrt(n),
# G = I, Q = 0.01 I, P0 = I; 1000 steps of 0.01 s, 1000 runs. Run it with
#   cargo run --release -- run benches/scenarios/dense{n}.toml --quiet
#   cargo run --release -- analytic benches/scenarios/dense{n}.toml
name = "dense{n}"
description = "Bench: dense LTI, n = {n}, 1000 steps x 1000 runs"
version = 1

[time]
dt_s = 0.01
duration_s = 10.0
record_every = 10

[model]
states = [{", ".join(f'{{ name = "x{i}", unit = "1" }}' for i in range(n))}]
F = {mat(f)}
G = {mat(eye)}
Q = {mat([[0.01 if i == j else 0.0 for j in range(n)] for i in range(n)])}
P0 = {mat(eye)}

[ensemble]
runs = 1000
seed = {n}
""")
