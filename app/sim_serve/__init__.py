"""``novaplan sim serve``: the simulated world served over the real services' contracts."""
