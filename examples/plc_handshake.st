(*
  wocfd Modbus/TCP handshake in IEC 61131-3 structured text (register map 1, docs/plc.md).

  FB_Wocfd sends one request (CAL, CAL FULL, VERIFY or ABORT) for a work object and returns
  the result: the stored frame from the scaled int32 registers (no REAL arithmetic on the
  words needed), the uncertainty, VERIFY's verdict and drift, or the two-digit error code.

  The Modbus transport is an instance of the PLC's client block. It is written here for
  Siemens MB_CLIENT (S7-1200/1500: MB_MODE 0 = read holding registers, 1 = write; MB_DATA_ADDR
  is the 1-based 4x address, 40001 + the protocol address of docs/plc.md). With another client
  block (Codesys ModbusTCP client, Beckhoff ModbusTcpReadRegs/WriteRegs) replace the two
  calls in ModbusRead / ModbusWrite; nothing else depends on the vendor.
  The example has not been run on a PLC. It parses with blark 0.8.3 (an IEC 61131-3 parser
  with the TwinCAT grammar: `blark parse examples/plc_handshake.st`), and the handshake it
  follows is the one the wocfd test suite drives (tests/test_plc_modbus.py).
*)

FUNCTION_BLOCK FB_Wocfd
VAR_INPUT
    Execute     : BOOL;     (* rising edge: send the request *)
    Code        : UINT;     (* 1 CAL, 2 CAL FULL, 3 VERIFY, 4 ABORT *)
    WorkObject  : UINT;     (* 1..9999 *)
    TimeoutRun  : TIME := T#10M;  (* then ABORT is sent *)
END_VAR
VAR_OUTPUT
    Busy        : BOOL;
    Done        : BOOL;     (* the run ended well: outputs below are valid *)
    Error       : BOOL;
    ErrorCode   : UINT;     (* refused (ACK_CODE) or failed (RUN_ERROR): docs/plc.md *)
    Progress    : UINT;     (* 0..100 % *)
    X_mm, Y_mm, Z_mm            : LREAL;   (* frame origin in the robot base frame *)
    Roll_deg, Pitch_deg, Yaw_deg : LREAL;  (* R = Rz(yaw) Ry(pitch) Rx(roll) *)
    Uncertainty_mm : LREAL;
    VerifyPass  : BOOL;
    Drift_mm    : LREAL;
END_VAR
VAR
    Step        : INT := 0;
    ExecuteOld  : BOOL;
    Map         : ARRAY[0..79] OF WORD;   (* the whole register map, one read *)
    Cmd         : ARRAY[0..3] OF WORD;    (* CMD_SEQ, CMD_CODE, CMD_WOBJ, CMD_SESSION *)
    Seq         : UINT := 0;
    Session     : UINT;
    Mb          : MB_CLIENT;              (* vendor block, see above *)
    MbReq       : BOOL;
    MbDone      : BOOL;
    MbError     : BOOL;
    AckTimer    : TON;
    RunTimer    : TON;
END_VAR

(* Steps 10, 20, 30, 40 are Modbus transfers: REQ is TRUE there and FALSE in the step after,
   so every transfer starts on a new rising edge of REQ. *)
MbReq := (Step = 10) OR (Step = 20) OR (Step = 30) OR (Step = 40);
IF Step = 20 THEN
    Mb(REQ := MbReq, DISCONNECT := FALSE, MB_MODE := 1, MB_DATA_ADDR := 40001,
       MB_DATA_LEN := 4, MB_DATA_PTR := Cmd);                 (* FC16: addresses 0-3 *)
ELSE
    Mb(REQ := MbReq, DISCONNECT := FALSE, MB_MODE := 0, MB_DATA_ADDR := 40001,
       MB_DATA_LEN := 80, MB_DATA_PTR := Map);                (* FC3: addresses 0-79 *)
END_IF;
MbDone := Mb.DONE;
MbError := Mb.ERROR;

AckTimer(IN := Step = 30 OR Step = 31, PT := T#2S);
RunTimer(IN := Step = 40 OR Step = 41, PT := TimeoutRun);

CASE Step OF
0:  (* idle: wait for a rising edge of Execute *)
    Busy := FALSE;
    IF Execute AND NOT ExecuteOld THEN
        Done := FALSE; Error := FALSE; ErrorCode := 0; VerifyPass := FALSE;
        Busy := TRUE; Step := 10;
    END_IF;

10: (* read the map: SESSION (11) and ACK_SEQ (12). Numbering from ACK_SEQ + 1 is rule 1 of
       docs/plc.md for a PLC that restarted; it holds for every request as well. *)
    IF MbDone THEN
        Session := WORD_TO_UINT(Map[11]);
        Seq := WORD_TO_UINT(Map[12]) + 1;
        IF Seq = 0 THEN Seq := 1; END_IF;       (* after 65535: skip 0 *)
        Cmd[0] := UINT_TO_WORD(Seq);
        Cmd[1] := UINT_TO_WORD(Code);
        Cmd[2] := UINT_TO_WORD(WorkObject);
        Cmd[3] := UINT_TO_WORD(Session);
        Step := 11;
    ELSIF MbError THEN
        Step := 90;
    END_IF;

11: Step := 20;

20: (* write the request: CMD_SEQ, CMD_CODE, CMD_WOBJ, CMD_SESSION in one FC16 *)
    IF MbDone THEN Step := 21; ELSIF MbError THEN Step := 90; END_IF;

21: Step := 30;

30: (* read until ACK_SEQ (12) = Seq; ACK_CODE (13) 0 = started *)
    IF MbDone THEN
        IF WORD_TO_UINT(Map[12]) = Seq THEN
            ErrorCode := WORD_TO_UINT(Map[13]);
            IF ErrorCode <> 0 THEN
                Error := TRUE; Step := 0;               (* refused: nothing moved *)
            ELSIF WORD_TO_UINT(Cmd[1]) = 4 THEN
                Done := (Code = 4); Error := NOT Done;  (* an ABORT was acknowledged *)
                IF Error THEN ErrorCode := 12; END_IF;
                Step := 0;
            ELSE
                Step := 41;
            END_IF;
        ELSIF AckTimer.Q THEN
            Step := 90;                             (* no answer within 2 s *)
        ELSE
            Step := 31;
        END_IF;
    ELSIF MbError THEN
        Step := 90;
    END_IF;

31: Step := 30;

40: (* read until RUN_SEQ (16) = Seq and STATE (14) is DONE (2) or ERROR (3) *)
    IF MbDone THEN
        Progress := WORD_TO_UINT(Map[19]);
        IF WORD_TO_UINT(Map[16]) = Seq AND WORD_TO_UINT(Map[14]) = 2 THEN
            Step := 50;
        ELSIF WORD_TO_UINT(Map[16]) = Seq AND WORD_TO_UINT(Map[14]) = 3 THEN
            ErrorCode := WORD_TO_UINT(Map[20]);      (* RUN_ERROR: 7 failed, 12 aborted ... *)
            Error := TRUE; Step := 0;
        ELSIF RunTimer.Q THEN
            Seq := Seq + 1;                          (* ABORT is a request like the others *)
            IF Seq = 0 THEN Seq := 1; END_IF;
            Cmd[0] := UINT_TO_WORD(Seq);
            Cmd[1] := UINT_TO_WORD(4);
            Step := 11;
        ELSE
            Step := 41;
        END_IF;
    ELSIF MbError THEN
        Step := 90;
    END_IF;

41: Step := 40;

50: (* done: the scaled int32 registers, high word first *)
    X_mm := DINT_TO_LREAL(Words(Map[54], Map[55])) / 1000.0;
    Y_mm := DINT_TO_LREAL(Words(Map[56], Map[57])) / 1000.0;
    Z_mm := DINT_TO_LREAL(Words(Map[58], Map[59])) / 1000.0;
    Roll_deg := DINT_TO_LREAL(Words(Map[60], Map[61])) / 10000.0;
    Pitch_deg := DINT_TO_LREAL(Words(Map[62], Map[63])) / 10000.0;
    Yaw_deg := DINT_TO_LREAL(Words(Map[64], Map[65])) / 10000.0;
    Uncertainty_mm := DINT_TO_LREAL(Words(Map[72], Map[73])) / 1000.0;
    VerifyPass := WORD_TO_UINT(Map[22]) = 1;            (* VERDICT *)
    Drift_mm := DINT_TO_LREAL(Words(Map[28], Map[29])) / 1000.0;
    (* RES_STATUS (41): 0 = the frame above is valid *)
    Done := WORD_TO_UINT(Map[41]) = 0;
    Error := NOT Done;
    IF Error THEN ErrorCode := WORD_TO_UINT(Map[41]); END_IF;
    Step := 0;

90: (* transport error or no acknowledgement; the next Execute starts again from reading *)
    Error := TRUE; ErrorCode := 0; Step := 0;
END_CASE;

ExecuteOld := Execute;
END_FUNCTION_BLOCK


(* two registers, high word first, as a two's-complement DINT *)
FUNCTION Words : DINT
VAR_INPUT
    High : WORD;
    Low  : WORD;
END_VAR
Words := DWORD_TO_DINT(SHL(WORD_TO_DWORD(High), 16) OR WORD_TO_DWORD(Low));
END_FUNCTION


(* usage: calibrate work object 1 when the cell asks for it, then verify every shift *)
PROGRAM Main
VAR
    Wocfd       : FB_Wocfd;
    StartCal    : BOOL;    (* e.g. from the HMI *)
    FrameX, FrameY, FrameZ : LREAL;
END_VAR
Wocfd(Execute := StartCal, Code := 1, WorkObject := 1);
IF Wocfd.Done THEN
    FrameX := Wocfd.X_mm; FrameY := Wocfd.Y_mm; FrameZ := Wocfd.Z_mm;
    StartCal := FALSE;
ELSIF Wocfd.Error THEN
    StartCal := FALSE;     (* Wocfd.ErrorCode: 4 busy, 5 not ready, 7 failed, 12 aborted ... *)
END_IF;
END_PROGRAM
