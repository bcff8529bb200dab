# Development stack. For now it runs the simulated node and decodes its stream; the
# gateway service (API, database, live map) joins in later steps of the roadmap.
# Validate without an engine: check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml
name: lidar-ips
services:
  sim:
    build: .
    image: lidar-ips:dev
    command: ["sim", "--scene", "paper-room", "--node", "cart-1", "--path", "static:M",
              "--seconds", "10", "-o", "/data/m.x2t"]
    volumes:
      - captures:/data
  decode:
    image: lidar-ips:dev
    command: ["decode", "/data/m.x2t"]
    depends_on:
      sim:
        condition: service_completed_successfully
    volumes:
      - captures:/data
volumes:
  captures: {}
