"""Treatment planning on the phantom patients: phantom -> dose engine -> dose matrix (cached)
-> per-beam features -> instance file; and plan quality: selected beams -> FMO -> dose -> DVH
metrics and the clinical check. Below the solvers: nothing here imports ``solvers``."""
