# OpenFLAME production deployment. Services (PostGIS, CoreDNS, registry, nodes) arrive with the
# parts that run them; see deploy/README.md.
name: openflame
services: {}
