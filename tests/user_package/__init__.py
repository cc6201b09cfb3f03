"""A stand-in for a user's own package: a task the project knows nothing about."""
