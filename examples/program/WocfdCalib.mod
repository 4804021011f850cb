MODULE WocfdCalib
    !**********************************************************************************
    ! WocfdCalib: the ABB robot program moves the robot for a wocfd calibration of a work
    ! object, then reads the measured frame into a wobjdata (docs/program.md).
    !
    ! Needs the PC Interface / Socket Messaging option (SocketCreate ...). wocfd config:
    !   robot:  {driver: program, port: 5021, bind: 0.0.0.0, terminator: CRLF}
    !   server: {port: 5020, allow: [<controller address>/32]}
    ! wocfd speaks ABB here: x, y, z in mm and the orient quaternion q1..q4 (q1 = scalar),
    ! the flange (tool0) in the robot base (wobj0). Every line either side sends fits a RAPID
    ! string (80 characters). Call WocfdCalibrate 1, wobjPart; from your main routine.
    ! Written from the RAPID reference (SocketSend, SocketReceive, StrFind, StrPart, StrToVal,
    ! NumToStr, CRobT, CalcJointT, MoveL); try it in RobotStudio's virtual controller first.
    !**********************************************************************************

    PERS string wocfdHost := "192.168.1.20";    ! the cell PC running wocfd
    CONST num cmdPort := 5020;                  ! command port: CAL, FRAME
    CONST num motionPort := 5021;               ! robot-program port: HELLO, NEXT, REFUSE
    CONST string CRLF := "\0D\0A";

    VAR socketdev cmdSock;
    VAR socketdev motionSock;
    VAR string rxBuf{2};                        ! received bytes not yet used, per socket
    PERS wobjdata wobjPart := [FALSE, TRUE, "", [[0, 0, 0], [1, 0, 0, 0]], [[0, 0, 0], [1, 0, 0, 0]]];

    PROC WocfdCalibrate(num wobjId, INOUT wobjdata result)
        VAR string reply;
        VAR string report := "NEXT";
        VAR num done := 0;                      ! number of the last move run (0: none yet)
        VAR bool started := FALSE;
        VAR num tries := 0;
        VAR robtarget here;
        VAR robtarget target;
        VAR speeddata speed;
        VAR num f{10};                          ! MOVE: n, v, w, x, y, z, q1..q4
        VAR num n;

        rxBuf{1} := "";
        rxBuf{2} := "";
        SocketCreate motionSock;
        SocketConnect motionSock, wocfdHost, motionPort \Time:=5;
        SocketCreate cmdSock;
        SocketConnect cmdSock, wocfdHost, cmdPort \Time:=5;

        ! 1. This program speaks the ABB convention.
        reply := Ask(motionSock, 1, "HELLO,ABB");
        IF reply <> "OK,HELLO,ABB" THEN
            ErrWrite "wocfd", "HELLO refused: " + reply;
            Stop;
        ENDIF

        ! 2. Lock-step: report the flange pose, get MOVE / WAIT / DONE / FAIL.
        WHILE TRUE DO
            here := CRobT(\Tool:=tool0 \WObj:=wobj0);
            reply := Ask(motionSock, 1, report + "," + NumToStr(done, 0) + "," + PoseText(here));
            report := "NEXT";
            IF StrPart(reply, 1, 4) = "WAIT" THEN
                ! wocfd has the pose: start the run once (ER,CAL,05 for a second or two
                ! after connecting: the daemon has not seen the pose yet; 04 right after
                ! an earlier run: retry).
                IF NOT started THEN
                    reply := Ask(cmdSock, 2, "CAL," + NumToStr(wobjId, 0));
                    started := StrPart(reply, 1, 6) = "OK,CAL";
                    IF NOT started THEN
                        tries := tries + 1;
                        IF (StrPart(reply, 1, 9) <> "ER,CAL,05" AND StrPart(reply, 1, 9) <> "ER,CAL,04")
                                OR tries > 20 THEN
                            ErrWrite "wocfd", "CAL refused: " + reply;
                            Stop;
                        ENDIF
                        WaitTime 0.5;
                    ENDIF
                ENDIF
            ELSEIF StrPart(reply, 1, 5) = "MOVE," THEN
                ! MOVE,<n>,<v mm/s>,<w deg/s>,x,y,z,q1,q2,q3,q4
                Fields StrPart(reply, 6, StrLen(reply) - 5), f;
                done := f{1};
                target := here;                 ! keeps robconf and external axes
                target.trans := [f{4}, f{5}, f{6}];
                target.rot := NOrient([f{7}, f{8}, f{9}, f{10}]);
                speed := [f{2}, f{3}, 5000, 1000];
                IF Reachable(target) THEN
                    ConfL \Off;                 ! the arm may change wrist config if it must
                    MoveL target, speed, fine, tool0 \WObj:=wobj0;
                ELSE
                    report := "REFUSE";         ! not run: wocfd picks another view
                ENDIF
            ELSEIF StrPart(reply, 1, 5) = "DONE," THEN
                GOTO finished;
            ELSE
                ! FAIL,<code>,<text> (12 = aborted) or ER,<verb>,<code>,<text>
                ErrWrite "wocfd calibration failed", reply;
                SocketClose motionSock;
                SocketClose cmdSock;
                Stop;
            ENDIF
        ENDWHILE
    finished:
        SocketClose motionSock;

        ! 3. The frame, as an ABB frame: OK,FRAME,<wobj>,x,y,z,q1,q2,q3,q4
        reply := Ask(cmdSock, 2, "FRAME," + NumToStr(wobjId, 0) + ",ABB");
        SocketClose cmdSock;
        n := StrLen("OK,FRAME," + NumToStr(wobjId, 0) + ",");
        IF StrPart(reply, 1, 9) <> "OK,FRAME," THEN
            ErrWrite "wocfd", "no frame: " + reply;
            Stop;
        ENDIF
        Fields StrPart(reply, n + 1, StrLen(reply) - n), f;
        result.uframe.trans := [f{1}, f{2}, f{3}];
        result.uframe.rot := NOrient([f{4}, f{5}, f{6}, f{7}]);
        result.oframe := [[0, 0, 0], [1, 0, 0, 0]];
        ! Use it: MoveL Offs(pPartPoint, 0, 0, 50), v100, fine, tGripper \WObj:=wobjPart;
    ERROR
        ! SocketConnect / SocketReceive time-outs and a closed socket end up here.
        ErrWrite "wocfd", "socket error " + NumToStr(ERRNO, 0);
        SocketClose motionSock;
        SocketClose cmdSock;
        Stop;
    ENDPROC

    ! One request line out, one reply line back (without its CR LF).
    FUNC string Ask(VAR socketdev sock, num buf, string line)
        VAR string chunk;
        VAR num eol;
        SocketSend sock \Str:=line + CRLF;
        eol := StrFind(rxBuf{buf}, 1, "\0A");
        WHILE eol > StrLen(rxBuf{buf}) DO
            ! a reply may arrive in pieces: collect up to the line end
            SocketReceive sock \Str:=chunk \Time:=10;
            rxBuf{buf} := rxBuf{buf} + chunk;
            eol := StrFind(rxBuf{buf}, 1, "\0A");
        ENDWHILE
        chunk := StrPart(rxBuf{buf}, 1, eol - 1);
        IF eol < StrLen(rxBuf{buf}) THEN
            rxBuf{buf} := StrPart(rxBuf{buf}, eol + 1, StrLen(rxBuf{buf}) - eol);
        ELSE
            rxBuf{buf} := "";
        ENDIF
        IF StrLen(chunk) > 0 AND StrPart(chunk, StrLen(chunk), 1) = "\0D" THEN
            chunk := StrPart(chunk, 1, StrLen(chunk) - 1);
        ENDIF
        RETURN chunk;
    ENDFUNC

    ! "x,y,z,q1,q2,q3,q4" of the flange: mm with 3 decimals, the quaternion with 6.
    FUNC string PoseText(robtarget p)
        RETURN NumToStr(p.trans.x, 3) + "," + NumToStr(p.trans.y, 3) + "," +
               NumToStr(p.trans.z, 3) + "," + NumToStr(p.rot.q1, 6) + "," +
               NumToStr(p.rot.q2, 6) + "," + NumToStr(p.rot.q3, 6) + "," +
               NumToStr(p.rot.q4, 6);
    ENDFUNC

    ! The comma-separated numbers of s into f{1}, f{2}, ...
    PROC Fields(string s, INOUT num f{*})
        VAR num start := 1;
        VAR num comma;
        VAR num i := 1;
        VAR bool ok;
        WHILE start <= StrLen(s) AND i <= Dim(f, 1) DO
            comma := StrFind(s, start, ",");
            ok := StrToVal(StrPart(s, start, comma - start), f{i});
            IF NOT ok THEN
                ErrWrite "wocfd", "not a number in: " + s;
                Stop;
            ENDIF
            start := comma + 1;
            i := i + 1;
        ENDWHILE
    ENDPROC

    ! Can the arm reach t with tool0? (CalcJointT raises ERR_ROBLIMIT when it cannot.)
    FUNC bool Reachable(robtarget t)
        VAR jointtarget j;
        j := CalcJointT(t, tool0 \WObj:=wobj0);
        RETURN TRUE;
    ERROR
        IF ERRNO = ERR_ROBLIMIT OR ERRNO = ERR_OUTSIDE_REACH THEN
            RETURN FALSE;
        ENDIF
        RAISE;
    ENDFUNC
ENDMODULE
