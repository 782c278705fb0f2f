"""Small shared helpers: atomic files, safe loading, user-facing errors, seeding."""
