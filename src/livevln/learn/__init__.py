"""Training the learned navigator in the embedded world: data from the expert, behaviour cloning,
DAgger and evaluation (above eval: it imports the world, the adapters and eval's episode runner;
only the CLI may import it)."""
