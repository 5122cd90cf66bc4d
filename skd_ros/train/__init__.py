"""Training of the networks: data, losses, loops."""
