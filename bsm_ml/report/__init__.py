"""The report stage: experiments (simulate -> MetaDetection -> calibrate) and figures."""
