"""Classical and paper baselines: local search, lognn-refine, GA, MLPs and training methods."""
