"""Tasks: environments and fitness functions the engine evolves controllers for."""
