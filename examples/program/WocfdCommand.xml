<!-- EthernetKRL channel to wocfd's command port (docs/program.md). Copy to
     C:\KRC\ROBOTER\Config\User\Common\EthernetKRL\ on the controller. The robot is the
     client (TYPE Server = the external system is the server). Lines end with CR LF both
     ways; RAW/STREAM hands the program one line per element (EKI >= 2.2). -->
<ETHERNETKRL>
  <CONFIGURATION>
    <EXTERNAL>
      <IP>192.168.1.20</IP>      <!-- the cell PC running wocfd -->
      <PORT>5020</PORT>          <!-- server.port in wocfd's config -->
      <TYPE>Server</TYPE>
    </EXTERNAL>
    <INTERNAL>
      <ENVIRONMENT>Program</ENVIRONMENT>
      <BUFFERING Limit="4"/>
      <TIMEOUT Connect="5000"/>
      <ALIVE Set_Flag="62"/>     <!-- $FLAG[62] is TRUE while connected -->
    </INTERNAL>
  </CONFIGURATION>
  <RECEIVE>
    <RAW>
      <ELEMENT Tag="Buffer" Type="STREAM" EOS="13,10" Size="128"/>
    </RAW>
  </RECEIVE>
  <SEND/>
</ETHERNETKRL>
