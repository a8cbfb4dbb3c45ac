"""Method III, inverse photon mapping (seed paper section 5): the photon forward model and its inverse."""
