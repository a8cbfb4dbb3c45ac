"""Method II, inverse radiosity (seed paper section 4): patches, form factors, the radiosity solve."""
