"""world_model.learned — the learned model: a PlaNet-style RSSM and everything that trains and plans with it.

``rssm`` (GRU deterministic + Gaussian stochastic state, encoder, decoder, reward head; the latent state
passed in and returned), ``networks``, ``training`` (the ELBO with its KL term, one step, validation, the
loop), ``adam`` (``FusedAdam``: torch's fused Adam kernel without ``torch.optim``), ``fused`` (the observe
loop with its hand-written backward), ``compiled`` (the observe loop under ``torch.compile``), ``critic``
(TD-MPC2's Q ensemble and the V ensemble, two-hot heads with a slow target), ``diagnosis`` (a model's
imagination and value against a real episode), ``training_run`` (a new run or one resumed from its checkpoint), ``fit``
(training on a fixed episode store with validation and checkpoints: train-model's loop), ``checkpoint``
(``latest.pt``), ``evaluators`` (``LatentEvaluator``: N candidate futures imagined in one batch) and its fast
path ``fast`` with the C kernels (``kernels.c``, built on first use by ``ckernels``).
"""
