"""Controllers: the answer type and protocol (command), one algorithm per module, the factory."""
