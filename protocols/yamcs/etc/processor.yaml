# Processor types of the `stu` instance.
realtime:
  services:
    - class: org.yamcs.StreamTmPacketProvider
    - class: org.yamcs.StreamTcCommandReleaser
    - class: org.yamcs.tctm.StreamParameterProvider
      args:
        streams: ["pp_realtime", "sys_param"]
    - class: org.yamcs.algorithms.AlgorithmManager
    - class: org.yamcs.parameter.LocalParameterManager
  config:
    subscribeAll: true
    # Limits of icd-output.md's fields (residual RMS, stars used, invalid solution, frozen,
    # rejected telecommand) raise alarms.
    alarm:
      parameterCheck: true
      parameterServer: enabled
    tmProcessor:
      ignoreOutOfContainerEntries: false

Archive:
  services:
    - class: org.yamcs.tctm.ReplayService
    - class: org.yamcs.algorithms.AlgorithmManager

ArchiveRetrieval:
  services:
    - class: org.yamcs.tctm.ReplayService
    - class: org.yamcs.algorithms.AlgorithmManager
  config:
    subscribeContainerArchivePartitions: false
