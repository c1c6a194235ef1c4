# Two machines: a robot computer with 4 robots and their event generators, and an edge machine with
# the estimator, the pool and the supervisor. Every link is mutual TLS, every router denies what the
# fleet does not grant (see `lmid deploy check deploy/fleet.example.yaml`).
#   lmid deploy certs  deploy/fleet.example.yaml --out /etc/lmid     # once; never overwrites a key
#   lmid deploy render deploy/fleet.example.yaml --out /etc/lmid     # after every change of this file
#   lmid launch deploy/fleet.example.yaml --host robots --deploy-dir /etc/lmid    # on the robot computer
#   lmid launch deploy/fleet.example.yaml --host edge --deploy-dir /etc/lmid      # on the edge machine
fleet: example
usrpwd: false
hosts:
  - name: robots
    listen: [tls/10.0.0.4:7447]
    connect: [edge]
    state_dir: /var/lib/lmid
    robots_per_process: 4
  - name: edge
    listen: [tls/10.0.0.5:7447]
    state_dir: /var/lib/lmid
robots:
  - {id: r1, host: robots, plant: pioneer-2at, sim: markov, rate_hz: 100}
  - {id: r2, host: robots, plant: pioneer-2at, sim: markov, rate_hz: 100}
  - {id: r3, host: robots, plant: pioneer-2at, sim: markov, rate_hz: 100}
  - {id: r4, host: robots, plant: pioneer-2at, sim: markov, rate_hz: 100}
estimators:
  - {name: edge, host: edge, robots: [r1, r2, r3, r4]}
supervisor: {host: edge}
pool: {host: edge}
observers:
  - {name: ops, host: edge}
