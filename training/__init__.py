"""Training code for DHI's models: datasets, losses, train and eval commands, plots, model cards."""
