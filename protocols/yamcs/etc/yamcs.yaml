# Yamcs server configuration for the stu-hil ground segment (see protocols/yamcs/README.md).
# Everything listens on loopback; change `address` to serve the web interface elsewhere.
services:
  - class: org.yamcs.http.HttpServer
    args:
      address: 127.0.0.1
      port: 8090

# Archive, relative to the directory Yamcs is started from.
dataDir: yamcs-data

instances:
  - stu

# Signs Yamcs' session tokens. Replace it on any installation others can reach.
secretKey: stu-hil-bench-only
