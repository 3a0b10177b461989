// node-opcua (an independent OPC UA stack) against `a-axis serve`: trust the server's
// certificate, connect with Basic256Sha256 SignAndEncrypt, log in, browse AAxis, read, write
// several items at once (one of them out of range), call Step and read the result. Prints one
// JSON line on stdout (node-opcua logs there too); the Python test (tests/test_opcua_interop.py) checks it.
//
//   node client.js ENDPOINT SERVER_CERT.der PKI_DIR USER PASSWORD
"use strict";
const fs = require("fs");
const {
    OPCUAClient, MessageSecurityMode, SecurityPolicy, AttributeIds, DataType, UserTokenType,
} = require("node-opcua-client");
const { OPCUACertificateManager } = require("node-opcua-certificate-manager");

const NAMESPACE = "urn:a-axis-twin";
const BUILD_INFO = { ProductName: "i=2261", ProductUri: "i=2262", SoftwareVersion: "i=2264" };

async function read(session, nodeId, attributeId = AttributeIds.Value) {
    const dv = await session.read({ nodeId, attributeId });
    return dv.value.value;
}

async function main() {
    const [url, serverCert, pki, userName, password] = process.argv.slice(2);
    const manager = new OPCUACertificateManager({
        rootFolder: pki, automaticallyAcceptUnknownCertificate: false,
    });
    await manager.initialize();
    // how a client trusts the twin: its certificate (runs/opcua-pki/server-cert.der) trusted once
    await manager.trustCertificate(fs.readFileSync(serverCert));
    const client = OPCUAClient.create({
        applicationName: "a-axis interop test", applicationUri: "urn:a-axis-test:node-opcua",
        endpointMustExist: false, clientCertificateManager: manager,
        securityMode: MessageSecurityMode.SignAndEncrypt,
        securityPolicy: SecurityPolicy.Basic256Sha256,
        connectionStrategy: { maxRetry: 0, initialDelay: 100, maxDelay: 200 },
        requestedSessionTimeout: 20000,
    });
    const out = {};
    await client.connect(url);
    try {
        out.endpoints = (await client.getEndpoints()).map(
            (e) => [e.securityPolicyUri.split("#")[1], MessageSecurityMode[e.securityMode]]);
        const session = await client.createSession(
            { type: UserTokenType.UserName, userName, password });
        try {
            const ns = (await session.readNamespaceArray()).indexOf(NAMESPACE);
            const axis = `ns=${ns};s=AAxis`;
            const id = (name) => `ns=${ns};s=${name}`;
            const browsed = await session.browse(axis);
            out.children = browsed.references.map((r) => r.browseName.name).sort();
            out.buildInfo = {};
            for (const [k, nodeId] of Object.entries(BUILD_INFO)) {
                out.buildInfo[k] = await read(session, nodeId);
            }
            out.unit = (await read(session, `ns=${ns};s=ActualPosition.EngineeringUnits`))
                .displayName.text;
            const double = (name, value) => ({
                nodeId: id(name), attributeId: AttributeIds.Value,
                value: { value: { dataType: DataType.Double, value } },
            });
            const codes = await session.write([
                double("TorqueCommand", 5.0), double("Setpoint", 3.0),
                { nodeId: id("ControlSource"), attributeId: AttributeIds.Value,
                  value: { value: { dataType: DataType.String, value: "external" } } },
            ]);
            out.writeCodes = codes.map((c) => c.name);
            const step = await session.call({
                objectId: axis, methodId: id("Step"),
                inputArguments: [{ dataType: DataType.UInt32, value: 10 }],
            });
            out.stepStatus = step.statusCode.name;
            out.advanced = step.outputArguments[0].value;
            const badStep = await session.call({
                objectId: axis, methodId: id("Step"),
                inputArguments: [{ dataType: DataType.UInt32, value: 0 }],
            });
            out.badStepStatus = badStep.statusCode.name;
            for (const name of ["SimTime", "AppliedTorque", "ActualPosition", "ControlSource",
                                "Status"]) {
                out[name] = await read(session, id(name));
            }
            // the double's bits, to compare with the twin's exactly
            const buf = Buffer.alloc(8);
            buf.writeDoubleBE(out.ActualPosition);
            out.ActualPositionHex = buf.toString("hex");
        } finally {
            await session.close();
        }
    } finally {
        await client.disconnect();
    }
    process.stdout.write(JSON.stringify(out) + "\n");
}

main().catch((err) => {
    process.stderr.write(`node-opcua client: ${err && err.message ? err.message : err}\n`);
    process.exit(1);
});
