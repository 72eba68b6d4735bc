"""Certified training: the certificate of Thm 2 / Thm 3 in the training loop (issue 11).

- :mod:`agents.certified.loss` -- the certificate-aware loss (torch, differentiable in the weights);
- :mod:`agents.certified.updates` -- certified updates (line search / rollback) and the files;
- :mod:`agents.certified.imitation` -- certified behaviour cloning;
- :mod:`agents.certified.structure` -- the error-coordinate first layer (certified BC's wide range);
- :mod:`agents.certified.callback` -- the SB3 callback for certified RL (and the governor switch);
- :mod:`agents.certified.relaxed` -- the relaxed LMI step (a penalty anchor for uncertified nets);
- :mod:`agents.certified.cli` -- ``nntrack train imitation --certified``.

Importing this package imports nothing heavy; torch and SB3 load with the submodules.
"""
