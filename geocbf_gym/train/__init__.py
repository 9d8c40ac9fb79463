"""Training, evaluation, reports and the command-line interface (the top layer).

Only this layer imports stable-baselines3 and torch.
"""
