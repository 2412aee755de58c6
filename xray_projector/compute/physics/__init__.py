"""X-ray physics: materials, spectra, tubes, focal spots, the detector model."""
