# Three sites, estimators sharded by robot: each site's edge machine identifies its own robots, the
# pool on the central machine adds their exact counts into one fleet estimate per plant, and the
# supervisor there keeps every robot under its optimal policy. Routers form a star around central.
fleet: three-sites
usrpwd: true          # every process also logs in with a password, on top of its certificate
hosts:
  - {name: central, listen: [tls/10.1.0.1:7447], state_dir: /var/lib/lmid}
  - {name: site-a, listen: [tls/10.1.1.1:7447], connect: [central], state_dir: /var/lib/lmid, robots_per_process: 8}
  - {name: site-b, listen: [tls/10.1.2.1:7447], connect: [central], state_dir: /var/lib/lmid, robots_per_process: 8}
  - {name: site-c, listen: [tls/10.1.3.1:7447], connect: [central], state_dir: /var/lib/lmid, robots_per_process: 8}
robots:
  - {id: a1, host: site-a}
  - {id: a2, host: site-a}
  - {id: b1, host: site-b}
  - {id: b2, host: site-b}
  - {id: c1, host: site-c, sim: physics}
estimators:
  - {name: site-a, host: site-a, robots: [a1, a2]}
  - {name: site-b, host: site-b, robots: [b1, b2]}
  - {name: site-c, host: site-c, robots: [c1]}
supervisor: {host: central}
pool: {host: central}
observers:
  - {name: dashboard, host: central}
