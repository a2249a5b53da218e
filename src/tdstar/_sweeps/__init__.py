"""The sweep layer: `sweep` over a batch or a path of `args`, in its three modes
(continuation along a path, independent points batched and sharded, pseudo-arclength
through folds), with the splitting of `args` and guesses and the progress meters.
"""
