"""Training: single experts, routers on frozen experts, and joint (end-to-end) consensus training."""
