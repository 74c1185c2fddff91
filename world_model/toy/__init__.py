"""world_model.toy — analytic toy worlds with known optima, for tests and the optimizer race.

``worlds`` (a linear-quadratic regulator with its Riccati optimum, a point mass) and ``terrains`` (the 2-D
race terrains: bowl, traps, rugged), and ``race``: every optimizer on them at an equal evaluation budget
(the library behind ``scripts/race.py``).
"""
