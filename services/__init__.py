"""cruciswab: Zenoh microservices that run a cruciform continuum robot through a throat-swab procedure."""
