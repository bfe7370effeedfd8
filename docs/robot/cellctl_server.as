.PROGRAM cc_comm()
  ; ---------------------------------------------------------------------
  ; cellctl robot-side server, PC program (run with PCEXECUTE 1: cc_comm).
  ; Protocol: docs/contracts.md section 2. Owns the TCP socket, answers PING,
  ; WHERE and STOP itself and hands MOVE/HOME to the robot program
  ; cc_motion through global variables. REFERENCE ONLY: never run on a
  ; controller here; see docs/robot/README.md for what is unverified.
  ; Keep every comment ASCII.
  ; ---------------------------------------------------------------------
  port = 49152          ; 8192..65535
  tout = 2              ; s; cellctl pings every 0.5 s, so 2 s of silence = PC lost
  $lf = $CHR(10)
  $cr = $CHR(13)
  cc_go = 0             ; 0 idle, 1 motion to cc_tgt requested (set here, cleared by cc_motion)
  cc_cur = 0            ; sequence number of the motion in flight, 0 = none
  cc_done = 0           ; cc_motion writes the sequence number it completed
10
  TCP_LISTEN .ret, port
  IF .ret < 0 THEN
    TWAIT 1
    GOTO 10
  END
20
  TCP_ACCEPT sock, port, 60, ip[1]
  IF sock < 0 THEN
    GOTO 20
  END
  $rest = ""
30
  CALL cc_report
  .num = 0
  TCP_RECV .ret, sock, $rbuf[1], .num, tout, 255
  IF .ret < 0 THEN
    ; -34024 receive timeout (no PING for tout s) or a dead connection: hold
    cc_cur = 0
    SIGNAL 2001
    TCP_CLOSE .ret2, sock
    GOTO 20
  END
  FOR .i = 1 TO .num
    $rest = $rest + $rbuf[.i]
  END
40
  IF INSTR(0, $rest, $lf) > 0 THEN
    $line = $DECODE($rest, $lf, 0)
    $tmp = $DECODE($rest, $lf, 1)
    IF LEN($line) > 0 THEN
      IF $MID($line, LEN($line), 1) == $cr THEN
        $line = $MID($line, 1, LEN($line) - 1)
      END
      CALL cc_line
    END
    GOTO 40
  END
  GOTO 30
.END

.PROGRAM cc_line()
  ; one command in $line: "VERB SEQ [numbers]"
  $verb = $DECODE($line, " ", 0)
  $tmp = $DECODE($line, " ", 1)
  $seq = $DECODE($line, " ", 0)
  $tmp = $DECODE($line, " ", 1)
  IF $verb == "PING" THEN
    $out = "PONG " + $seq
  ELSE
    IF $verb == "STOP" THEN
      cc_cur = 0                  ; a DONE still to come is not reported
      SIGNAL 2001                 ; ONI 2001 in cc_motion cancels the motion now
      $out = "ACK " + $seq
    ELSE
      IF $verb == "WHERE" THEN
        HERE .now
        POINT .rel = -cc_home + .now
        DECOMPOSE .v[0] = .rel
        $out = "POSE " + $seq + $ENCODE(/F10.3, .v[0], /F10.3, .v[1], /F10.3, .v[2], /F10.3, .v[3], /F10.3, .v[4], /F10.3, .v[5])
      ELSE
        IF ($verb == "MOVE") OR ($verb == "HOME") THEN
          CALL cc_start
        ELSE
          $out = "ERR " + $seq + " 3 unknown command"
        END
      END
    END
  END
  CALL cc_send
.END

.PROGRAM cc_start()
  ; MOVE SEQ X Y Z O A T SPEED or HOME SEQ: check, hand over, ACK
  IF (cc_go <> 0) OR (cc_cur <> 0) THEN
    $out = "ERR " + $seq + " 2 busy"
    RETURN
  END
  IF TASK(1) <> 1 THEN
    $out = "ERR " + $seq + " 21 robot program cc_motion not running"
    RETURN
  END
  IF $verb == "HOME" THEN
    POINT cc_tgt = cc_home
    cc_spd = cc_hspd
  ELSE
    FOR .i = 0 TO 6
      $f = $DECODE($line, " ", 0)
      $tmp = $DECODE($line, " ", 1)
      .v[.i] = VAL($f)
    END
    POINT cc_tgt = cc_home + TRANS(.v[0], .v[1], .v[2], .v[3], .v[4], .v[5])
    cc_spd = .v[6]
  END
  IF INRANGE(cc_tgt) <> 0 THEN
    $out = "ERR " + $seq + " 10 target out of reach"
    RETURN
  END
  cc_seq = VAL($seq)
  cc_cur = cc_seq
  $cur = $seq
  cc_go = 1
  $out = "ACK " + $seq
.END

.PROGRAM cc_report()
  ; DONE when cc_motion finished the motion in flight, ERR when it died
  IF cc_cur == 0 THEN
    RETURN
  END
  IF cc_done == cc_cur THEN
    $out = "DONE " + $cur
    cc_cur = 0
    CALL cc_send
    RETURN
  END
  IF TASK(1) <> 1 THEN
    $out = "ERR " + $cur + " 20 robot program stopped during the motion"
    cc_cur = 0
    cc_go = 0
    CALL cc_send
  END
.END

.PROGRAM cc_send()
  $sbuf[1] = $out + $cr + $lf
  TCP_SEND .ret, sock, $sbuf[1], 1, tout
.END

.PROGRAM cc_motion()
  ; robot program (EXECUTE cc_motion, REPEAT mode): runs the motions.
  ; cc_home is the home tool pose in force at calibration (taught, see README).
  cc_hspd = 100         ; mm/s, must match cellctl's robot.home_speed
  ACCURACY 1 ALWAYS
  SIGNAL -2001
  ONI 2001 CALL cc_halt
  WHILE TRUE DO
    WAIT cc_go == 1
    .seq = cc_seq
    SPEED cc_spd MM/S
    LMOVE cc_tgt
    BREAK                 ; until the robot is really there
    cc_go = 0
    cc_done = .seq
  END
.END

.PROGRAM cc_halt()
  ; ONI 2001 handler: the motion is already cancelled; clear and re-arm
  cc_go = 0
  SIGNAL -2001
  ONI 2001 CALL cc_halt
.END
