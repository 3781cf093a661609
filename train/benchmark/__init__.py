"""The measuring stick: the frozen test sets, the bound's floor, the families registry, the
fronts and their comparison, learned-controller statistics, robustness, the report and
plots, and `score()` for an outside controller. `python -m train.benchmark` runs it."""
