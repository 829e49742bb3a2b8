"""NovaPlan applications: the operator console, the HTTP API and the CLI (thin over the core)."""
