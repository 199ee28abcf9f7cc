# Yamcs instance `stu`: receives the daemon's CCSDS telemetry over UDP (icd-output.md 1-3, 5.4)
# and sends it telecommands (icd-output.md 5).
services:
  - class: org.yamcs.archive.XtceTmRecorder
  - class: org.yamcs.archive.ParameterRecorder
  - class: org.yamcs.archive.AlarmRecorder
  - class: org.yamcs.archive.EventRecorder
  - class: org.yamcs.archive.ReplayServer
  - class: org.yamcs.archive.CommandHistoryRecorder
  - class: org.yamcs.ProcessorCreatorService
    args:
      name: realtime
      type: realtime

dataLinks:
  # The daemon's `output.udp` destination.
  - name: tm
    class: org.yamcs.tctm.UdpTmDataLink
    stream: tm_realtime
    port: 10015
    # UDP datagrams are truncated to this many bytes. The default (1500) is less than a centroid
    # packet with 41 or more stars (16 + 6 + 36 n bytes; 64 stars: 2326 bytes, the ICD's limit of
    # 1024 stars: 36 886 bytes). 65536 holds any UDP datagram, so nothing is ever cut.
    maxLength: 65536
    packetPreprocessorClassName: org.yamcs.tctm.GenericPacketPreprocessor
    packetPreprocessorArgs:
      # Generation time = reception time (Yamcs' wall clock). The packet's CUC time is the
      # tracker's clock since its power-on (icd-output.md 2.2), not a date; it stays available
      # as the parameters tracker_time_coarse / tracker_time_fine.
      timestampOffset: -1
      # The 4 bytes at offset 0 (packet id and sequence control): distinct per APID and packet,
      # which is what the archive needs to tell packets of the same millisecond apart.
      seqCountOffset: 0
      # The Packet Error Control of icd-output.md 2.3 (CRC-16/IBM-3740 = Yamcs' CRC-16-CCIIT
      # with its default initial value 0xFFFF). A packet that fails it is marked invalid and
      # raises a CORRUPTED_PACKET event.
      errorDetection:
        type: CRC-16-CCIIT
      rootContainer: /stu_hil/ccsds_tm

  # The daemon's `telecommand.listen` address.
  - name: tc
    class: org.yamcs.tctm.UdpTcDataLink
    stream: tc_realtime
    host: 127.0.0.1
    port: 10025
    # Fills the sequence count (per APID, from 0) and the length, appends the PEC and records
    # the sequence count as `ccsds-seqcount` in the command history, where the XTCE verifier
    # matches it against the daemon's acknowledgement (icd-output.md 5.4).
    commandPostprocessorClassName: org.yamcs.pus.PusCommandPostprocessor
    commandPostprocessorArgs:
      errorDetection:
        type: CRC-16-CCIIT

mdb:
  - type: xtce
    args:
      file: mdb/stu-hil.xml

streamConfig:
  tm:
    - name: tm_realtime
      processor: realtime
  cmdHist: ["cmdhist_realtime", "cmdhist_dump"]
  event: ["events_realtime", "events_dump"]
  param: ["pp_realtime", "sys_param", "proc_param"]
  parameterAlarm: ["alarms_realtime"]
  tc:
    - name: tc_realtime
      processor: realtime
