"""Training stages: offline pretraining, online fine-tuning, and what every training run shares."""
