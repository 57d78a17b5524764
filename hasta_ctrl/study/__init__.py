"""The paper's simulation study: grids and sweeps (:mod:`~hasta_ctrl.study.sweep`), the claims
(:mod:`~hasta_ctrl.study.claims`), the figures (:mod:`~hasta_ctrl.study.figures`) and
``hasta reproduce`` (:mod:`~hasta_ctrl.study.reproduce`)."""
