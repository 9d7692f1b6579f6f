"""A trained actor outside training: TorchScript / torch.export export, the real-time loop, online fine-tuning."""
