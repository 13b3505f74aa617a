"""Training: geometry pretraining of small GFMs, policy SFT with a frozen GFM, the shared loop,
checkpoints with exact resume, and multi-process launch (DDP / FSDP through torchrun)."""
