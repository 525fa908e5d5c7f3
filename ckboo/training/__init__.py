"""Training the DQN agent (:mod:`ckboo.training.train_dqn`) from demonstrations of the ILS
solver (:mod:`ckboo.training.demonstrations`): a layer above ``solvers/``, so that the agent's
own pieces in :mod:`ckboo.rl` never import a solver."""
