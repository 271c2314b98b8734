"""The part of grpcurl's command line that README.md uses, on server reflection alone.

grpcurl is not installable on the CI machines, so CI runs the README's grpcurl commands with this
stand-in instead (`tests/readme_grpcurl.rs`): like grpcurl it knows no .proto files, resolves
every service, method and message through the server's reflection service, reads requests as
JSON (`-d '{...}'`, or `-d @` for a stream of JSON messages on stdin), prints each response
message as JSON, and on an error prints the status and exits with 64 + the gRPC status code.

Usage: grpcurl.py [-plaintext] [-H 'name: value']... [-d DATA] HOST:PORT (list [SERVICE] |
describe SYMBOL | SERVICE/METHOD)

With GRPCURL_LOG set, each call also appends one JSON line to that file: the command, the method,
the status code name and the responses, for the test to check.
"""
import json
import os
import sys

import grpc
from google.protobuf import descriptor_pool, json_format
from google.protobuf.message_factory import GetMessageClass
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

STATUS_OFFSET = 64


def parse_args(argv):
    plaintext, headers, data, positional = False, [], None, []
    args = iter(argv)
    for arg in args:
        if arg == "-plaintext":
            plaintext = True
        elif arg == "-H":
            name, _, value = next(args).partition(":")
            headers.append((name.strip().lower(), value.strip()))
        elif arg == "-d":
            data = next(args)
        elif arg.startswith("-"):
            raise SystemExit(f"grpcurl.py: flag {arg} is not supported")
        else:
            positional.append(arg)
    if not plaintext:
        raise SystemExit("grpcurl.py: only -plaintext connections are supported")
    if not positional:
        raise SystemExit("grpcurl.py: no address")
    return headers, data, positional[0], positional[1:]


def json_messages(text):
    """The JSON objects of `text`, one after another, as grpcurl reads a request stream."""
    decoder, position, messages = json.JSONDecoder(), 0, []
    while True:
        while position < len(text) and text[position].isspace():
            position += 1
        if position == len(text):
            return messages
        message, position = decoder.raw_decode(text, position)
        messages.append(message)


def log(entry):
    path = os.environ.get("GRPCURL_LOG")
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(entry) + "\n")


def describe(pool, symbol):
    try:
        service = pool.FindServiceByName(symbol)
    except KeyError:
        message = pool.FindMessageTypeByName(symbol)
        print(f"{message.full_name} is a message:")
        for field in message.fields:
            print(f"  {field.name} = {field.number};")
        return
    print(f"{service.full_name} is a service:")
    for method in service.methods:
        request = ("stream " if method.client_streaming else "") + method.input_type.full_name
        response = ("stream " if method.server_streaming else "") + method.output_type.full_name
        print(f"  rpc {method.name} ( {request} ) returns ( {response} );")


def call(channel, pool, target, headers, data, command):
    service_name, _, method_name = target.replace("/", ".").rpartition(".")
    method = pool.FindServiceByName(service_name).methods_by_name[method_name]
    request_class = GetMessageClass(method.input_type)
    response_class = GetMessageClass(method.output_type)
    text = sys.stdin.read() if data == "@" else (data or "{}")
    requests = [json_format.ParseDict(m, request_class()) for m in json_messages(text)]
    path = f"/{service_name}/{method_name}"
    kinds = {
        (False, False): channel.unary_unary,
        (False, True): channel.unary_stream,
        (True, False): channel.stream_unary,
        (True, True): channel.stream_stream,
    }
    stub = kinds[(method.client_streaming, method.server_streaming)](
        path, request_serializer=request_class.SerializeToString, response_deserializer=response_class.FromString
    )
    request = iter(requests) if method.client_streaming else (requests[0] if requests else request_class())
    responses = []
    try:
        answer = stub(request, metadata=headers or None, timeout=300)
        for response in answer if method.server_streaming else [answer]:
            responses.append(json_format.MessageToDict(response))
            print(json_format.MessageToJson(response))
    except grpc.RpcError as error:
        code = error.code()
        print(f"ERROR:\n  Code: {code.name}\n  Message: {error.details()}", file=sys.stderr)
        log({"command": command, "method": path, "code": code.name, "message": error.details(), "responses": responses})
        return STATUS_OFFSET + code.value[0]
    log({"command": command, "method": path, "code": "OK", "responses": responses})
    return 0


def main(argv):
    headers, data, address, rest = parse_args(argv)
    channel = grpc.insecure_channel(address)
    grpc.channel_ready_future(channel).result(timeout=10)
    database = ProtoReflectionDescriptorDatabase(channel)
    pool = descriptor_pool.DescriptorPool(database)
    command = rest[0] if rest else "list"
    if command == "list":
        if len(rest) > 1:
            for method in pool.FindServiceByName(rest[1]).methods:
                print(method.full_name)
        else:
            for name in sorted(database.get_services()):
                print(name)
        log({"command": "list", "code": "OK"})
        return 0
    if command == "describe":
        describe(pool, rest[1])
        log({"command": "describe", "code": "OK"})
        return 0
    return call(channel, pool, command, headers, data, "call")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
