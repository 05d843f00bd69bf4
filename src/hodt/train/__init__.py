"""Training stages: offline pretraining (and, later, online fine-tuning)."""
