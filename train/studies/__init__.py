"""Studies beside the benchmark: the paper reproduction and the λ × saturation ×
frequency-error sweep. They import `flexjax` only; their commands are `train.reproduce`
and `train.sweep`."""
