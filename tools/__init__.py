"""Developer tools that are not the product: the scripted procedure check, one-off data migrations."""
