"""formation-gcs."""
