"""Tailoring the tree a user keeps: what turns learnt trees (or any teacher) into one small, good tree.

* :mod:`cqi.tailor.procedure`: the training procedure behind ``cqi.train`` and ``cqi train`` (restarts,
  keep-best, distillation, refinement), as presets record it;
* :mod:`cqi.tailor.distill`: a small tree fitted to a teacher's decisions by DAgger;
* :mod:`cqi.tailor.fit`: the CART fit distillation calls;
* :mod:`cqi.tailor.refine`: a search over a tree's tests, actions and structure, judged by return.

This layer sits above the learners (it trains them) and below the experiments (which tune and
reproduce with it).
"""
