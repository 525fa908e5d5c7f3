"""Instance data: the generator of the fixed sets, the training family, hostile-input mutations,
set fingerprints and best-known values."""
