"""What every stage may use: the error type for user mistakes, camera geometry, and the file formats
between stages (hloc pose files, query results)."""
