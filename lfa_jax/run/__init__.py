"""Running experiments: the training loop, the seed axis, the workdir layout."""
