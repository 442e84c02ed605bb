"""Training the compact correspondence model on rendered crops."""
