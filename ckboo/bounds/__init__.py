"""Certified lower bounds on the objective, each recomputable from the instance file: solver-free
(QCR, combinatorial) and the pair LP with its Shor SDP, their certificates and reduced-cost
fixing, and the branch and bound over beams that proves a plan optimal."""
